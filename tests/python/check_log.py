#!/usr/bin/env python3
"""Decode every message of an occ log with the official MCAP Python packages.

Usage: check_log.py LOG.mcap [--points /lidar/points] [--tf /tf] [--boxes /annotations/cuboids]

Prints message counts per topic and checks that foxglove.PointCloud, foxglove.FrameTransform
and foxglove.SceneUpdate messages decode and are sane. Exits 1 on any failure, 2 on bad usage.
"""

import argparse
import math
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

FLOAT32 = 7  # foxglove.PackedElementField.NumericType.FLOAT32


def check_point_cloud(msg, where, errors):
    names = {f.name: f for f in msg.fields}
    for axis in ("x", "y", "z"):
        f = names.get(axis)
        if f is None:
            errors.append(f"{where}: PointCloud has no field {axis!r}")
        elif f.type != FLOAT32:
            errors.append(f"{where}: PointCloud field {axis!r} has type {f.type}, expected FLOAT32")
        elif f.offset + 4 > msg.point_stride:
            errors.append(f"{where}: field {axis!r} at offset {f.offset} exceeds stride {msg.point_stride}")
    if msg.point_stride == 0:
        errors.append(f"{where}: point_stride is 0")
    elif len(msg.data) % msg.point_stride != 0:
        errors.append(f"{where}: data length {len(msg.data)} is not a multiple of stride {msg.point_stride}")
    if not msg.frame_id:
        errors.append(f"{where}: PointCloud has an empty frame_id")


def check_frame_transform(msg, where, errors):
    if not msg.parent_frame_id or not msg.child_frame_id:
        errors.append(f"{where}: FrameTransform without parent or child frame")
    t, q = msg.translation, msg.rotation
    values = [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
    if not all(math.isfinite(v) for v in values):
        errors.append(f"{where}: FrameTransform has non-finite values")
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if abs(norm - 1.0) > 1e-6:
        errors.append(f"{where}: FrameTransform rotation has norm {norm}")


def check_scene_update(msg, where, errors):
    for e in msg.entities:
        if not e.id:
            errors.append(f"{where}: SceneEntity without id")
        for c in e.cubes:
            s = c.size
            if not (s.x >= 0 and s.y >= 0 and s.z >= 0):
                errors.append(f"{where}: cube of {e.id!r} has size {s.x}, {s.y}, {s.z}")


CHECKS = {
    "foxglove.PointCloud": check_point_cloud,
    "foxglove.FrameTransform": check_frame_transform,
    "foxglove.SceneUpdate": check_scene_update,
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("--points", default="/lidar/points")
    ap.add_argument("--tf", default="/tf")
    ap.add_argument("--boxes", default="/annotations/cuboids")
    args = ap.parse_args()

    errors = []
    counts = Counter()
    schemas = {}
    try:
        with open(args.log, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message, decoded in reader.iter_decoded_messages():
                name = schema.name if schema else ""
                counts[channel.topic] += 1
                schemas[channel.topic] = name
                where = f"{args.log}: {channel.topic} message {counts[channel.topic] - 1} (log time {message.log_time} ns)"
                check = CHECKS.get(name)
                if check is not None:
                    check(decoded, where, errors)
    except Exception as e:  # noqa: BLE001 - any decoding failure is a failed check
        errors.append(f"{args.log}: reading failed: {type(e).__name__}: {e}")

    for topic in sorted(counts):
        print(f"{topic:<28} {schemas[topic]:<26} {counts[topic]:>8}")
    expected = {
        args.points: "foxglove.PointCloud",
        args.tf: "foxglove.FrameTransform",
        args.boxes: "foxglove.SceneUpdate",
    }
    for topic, schema in expected.items():
        if counts[topic] == 0:
            errors.append(f"{args.log}: no messages on {topic}")
        elif schemas[topic] != schema:
            errors.append(f"{args.log}: {topic} has schema {schemas[topic]!r}, expected {schema}")

    for e in errors[:50]:
        print(f"FAIL {e}", file=sys.stderr)
    if len(errors) > 50:
        print(f"FAIL ... and {len(errors) - 50} more", file=sys.stderr)
    if errors:
        return 1
    print(f"ok: {sum(counts.values())} messages decoded")
    return 0


if __name__ == "__main__":
    sys.exit(main())
