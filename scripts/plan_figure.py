#!/usr/bin/env python3
"""Puts the planning panels of `occ eval --figures` PNGs side by side, enlarged (RESULTS.md).

Usage: scripts/plan_figure.py OUT.png SCALE FIGURE.png...
Each FIGURE is an `occ eval` figure of the cpu grid (160 x 256 cells per panel); its
bottom-left panel shows the plan (green), the expert (magenta), the oracle candidate (cyan)
and the planner's prior (grey; constant speed or constant acceleration, as the scorer ran) over the last horizon's forecast. The
panel's forward half (the ego at the bottom edge) is cut out, scaled by SCALE and the
panels are written next to each other. Standard library only (zlib PNG, 8-bit RGB).
"""
import struct
import sys
import zlib

PANEL_W, PANEL_L, LABEL, GAP = 160, 256, 9, 4


def read_png(path):
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG"
    pos, idat, w = 8, b"", 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h, depth, color = struct.unpack(">IIBB", body[:10])
            assert (depth, color) == (8, 2), f"{path}: only 8-bit RGB PNGs"
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw, stride, rows, prev = zlib.decompress(idat), 3 * w, [], bytearray(3 * w)
    for r in range(h):
        f, line = raw[r * (stride + 1)], bytearray(raw[r * (stride + 1) + 1:(r + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - 3] if i >= 3 else 0
            b, c = prev[i], prev[i - 3] if i >= 3 else 0
            if f == 1:
                line[i] = (line[i] + a) & 255
            elif f == 2:
                line[i] = (line[i] + b) & 255
            elif f == 3:
                line[i] = (line[i] + (a + b) // 2) & 255
            elif f == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                line[i] = (line[i] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
        rows.append(line)
        prev = line
    return w, h, rows


def write_png(path, w, h, rows):
    raw = b"".join(b"\x00" + bytes(r) for r in rows)
    chunk = lambda k, b: struct.pack(">I", len(b)) + k + b + struct.pack(">I", zlib.crc32(k + b))
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    open(path, "wb").write(png + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def main():
    out, scale, figures = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    top = (PANEL_L + LABEL + GAP) + LABEL  # the bottom row's first pixel row
    rows_kept = PANEL_L // 2 + 8  # the forward half and the ego
    panels = []
    for f in figures:
        _, _, rows = read_png(f)
        panels.append([rows[top + r][:3 * PANEL_W] for r in range(rows_kept)])
    w = len(panels) * (PANEL_W * scale + GAP) - GAP
    out_rows = []
    for r in range(rows_kept):
        line = bytearray()
        for k, p in enumerate(panels):
            src = p[r]
            for c in range(PANEL_W):
                line += bytes(src[3 * c:3 * c + 3]) * scale
            if k + 1 < len(panels):
                line += b"\x00" * (3 * GAP)
        out_rows.extend([line] * scale)
    write_png(out, w, len(out_rows), out_rows)


if __name__ == "__main__":
    main()
