"""Writes the vendor reference decodings in this folder (see README.md).

Run with the Ouster SDK from PyPI (`pip install ouster-sdk==1.0.1`, which brings numpy) in a
scratch virtual environment; the crate never runs this. For each capture it decodes every frame
with the vendor's own pcap reader and frame batcher, checks the RANGE field against the digest
the vendor committed with the capture (where there is one), and writes one frame's Cartesian
points, computed by the vendor's `XYZLut` (sensor frame, metres), as little-endian f32 triples,
column-major: point (column c, beam b) starts at float index 3 * (c * H + b). A pixel without a
return (RANGE == 0) is (0, 0, 0), as the vendor writes it.
"""
import hashlib, json, sys, warnings
import numpy as np
from ouster.sdk import core, pcap

warnings.simplefilter("ignore")

def md5(a):
    return hashlib.md5(a.tobytes()).hexdigest()

def main(pcap_path, meta_path, frame_id, out_prefix, digest_path=None):
    src = pcap.PcapScanSource(pcap_path, meta=[meta_path])
    info = src.sensor_info[0]
    lut = core.XYZLut(info, use_extrinsics=False)
    frames = [f for fs in src for f in fs if f is not None]
    if digest_path:
        want = json.load(open(digest_path))["scans"]
        got = [(str(f.frame_id), md5(f.field("RANGE"))) for f in frames]
        assert got == [(s["FRAME_ID"], s["RANGE"]) for s in want], (got, want)
    f = next(f for f in frames if f.frame_id == frame_id)
    assert f.complete()
    rng = f.field("RANGE")
    xyz = lut(rng)  # H x W x 3, metres, staggered (column = measurement id)
    h, w = rng.shape
    xyz_cm = np.ascontiguousarray(xyz.transpose(1, 0, 2)).astype("<f4")
    xyz_cm.tofile(out_prefix + ".xyz.f32")
    side = {
        "capture": pcap_path.split("/")[-1],
        "metadata": meta_path.split("/")[-1],
        "udp_profile_lidar": str(info.format.udp_profile_lidar),
        "frame_id": int(f.frame_id),
        "frames_in_capture": [int(g.frame_id) for g in frames],
        "pixels_per_column": int(h),
        "columns_per_frame": int(w),
        "points_with_return": int(np.count_nonzero(rng)),
        "first_column_timestamp_ns": int(f.timestamp[0]),
        "last_column_timestamp_ns": int(f.timestamp[-1]),
        "range_md5": md5(rng),
        "layout": "little-endian f32 x_m, y_m, z_m; column-major: index 3*(column*H + beam); (0,0,0) = no return",
        "produced_by": "ouster-sdk 1.0.1 (PyPI): pcap.PcapScanSource + core.XYZLut(info, use_extrinsics=False)",
    }
    json.dump(side, open(out_prefix + ".json", "w"), indent=1)
    print(side)

if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0], a[1], int(a[2]), a[3], a[4] if len(a) > 4 else None)
