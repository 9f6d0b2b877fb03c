#!/usr/bin/env python3
"""Prints RESULTS.md's tables from a scripts/train_shipped.sh output folder.

Usage: scripts/results_table.py OUT_DIR [SPLIT]
Reads OUT_DIR/eval_<SPLIT>_<model>.json (occ eval --json; SPLIT val or test, default test)
and OUT_DIR/<variant>/train.jsonl.
"""
import json
import sys
from pathlib import Path

MODELS = ["prior", "ours", "ff", "il", "persistence"]


def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"


def main() -> None:
    out = Path(sys.argv[1])
    split = sys.argv[2] if len(sys.argv) > 2 else "test"
    reports = {}
    for m in MODELS:
        p = out / f"eval_{split}_{m}.json"
        if p.exists():
            reports[m] = json.loads(p.read_text())
    print("| model | abs-rel | BCE | F1 | AP | forecasts |")
    print("|---|---|---|---|---|---|")
    for m, r in reports.items():
        mean = r["mean"]
        print(f"| {m} | {fmt(mean['abs_rel'])} | {fmt(mean['bce'])} | {fmt(mean['f1'])} "
              f"| {fmt(mean['ap'])} | {r['forecasts_evaluated']} |")
    print()
    horizons = next(iter(reports.values()))["horizons_s"] if reports else []
    print("| model | metric | " + " | ".join(f"{h:.1f} s" for h in horizons) + " |")
    print("|---|---|" + "---|" * len(horizons))
    for m, r in reports.items():
        for k in ["f1", "ap"]:
            print(f"| {m} | {k} | " + " | ".join(fmt(v) for v in r[k]) + " |")
    print()
    print("| model | L2 1 s | L2 2 s | L2 3 s | box coll. 1/2/3 s (%) | point coll. 1/2/3 s (%) | plans |")
    print("|---|---|---|---|---|---|---|")
    for m, r in reports.items():
        l2 = r["l2_m"]
        box = "/".join(fmt(v, 2) for v in r["box_collision_pct"])
        pt = "/".join(fmt(v, 2) for v in r["point_collision_pct"])
        print(f"| {m} | {fmt(l2[0], 2)} | {fmt(l2[1], 2)} | {fmt(l2[2], 2)} | {box} | {pt} "
              f"| {r['planning']['samples']} |")
    print()
    print("| variant | samples | Adam steps | first 100: occ loss / plan loss | last 100: occ loss / plan loss |")
    print("|---|---|---|---|---|")
    for v in ["prior", "ours", "ff", "il"]:
        p = out / v / "train.jsonl"
        if not p.exists():
            continue
        rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]

        def mean_losses(part):
            cols = list(zip(*[r["losses"] for r in part]))
            return " / ".join(fmt(sum(c) / len(c)) for c in cols)

        print(f"| {v} | {len(rows)} | {rows[-1]['steps']} | {mean_losses(rows[:100])} "
              f"| {mean_losses(rows[-100:])} |")


if __name__ == "__main__":
    main()
