#!/usr/bin/env python3
"""Prints RESULTS.md's tables from a scripts/train_shipped.sh output folder.

Usage: scripts/results_table.py OUT_DIR [SPLIT]
Reads OUT_DIR/eval_<SPLIT>_<model>.json (occ eval --json; SPLIT val or test, default test)
and OUT_DIR/<variant>/train.jsonl.
"""
import json
import sys
from pathlib import Path

MODELS = ["prior", "prior_cal", "ours", "ours_cal", "ff", "ff_cal", "il", "il_cal", "persistence"]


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
    print("| model / row | L2 1 / 2 / 3 s (m) | box coll. 1 / 2 / 3 s (%) | point coll. 1 / 2 / 3 s (%) | plans |")
    print("|---|---|---|---|---|")

    def plan_row(label, rep):
        three = lambda v, d: " / ".join(fmt(x, d) for x in v)
        print(f"| {label} | {three(rep['l2_m'], 2)} | {three(rep['box_collision_pct'], 1)} "
              f"| {three(rep['point_collision_pct'], 1)} | {rep['samples']} |")

    for part, title in [("on_grid", "expert on the grid"), ("off_grid", "expert leaves the grid")]:
        print(f"| *{title}* | | | | |")
        refs = None
        for m, r in reports.items():
            rows = {row["name"]: row for row in r.get("planning_rows", {}).get("rows", [])}
            if "model" in rows:
                plan_row(m, rows["model"][part])
                refs = rows
        for name in ["constant", "constant_accel", "oracle", "oracle_turns"]:
            if refs and name in refs and refs[name][part]["samples"] > 0:
                plan_row(name, refs[name][part])
    print()
    print("| variant | samples | Adam steps | first 100: occ loss / plan loss | last 100: occ loss / plan loss |")
    print("|---|---|---|---|---|")
    for v in ["prior", "ours", "ff", "il"]:
        p = out / v / "train.jsonl"
        if not p.exists():
            continue
        rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]

        def mean_losses(part):
            key = "raw_losses" if "raw_losses" in part[0] else "losses"
            cols = list(zip(*[r[key] for r in part]))
            return " / ".join(fmt(sum(x for x in c if x is not None) / max(1, sum(x is not None for x in c))) for c in cols)

        print(f"| {v} | {len(rows)} | {rows[-1]['steps']} | {mean_losses(rows[:100])} "
              f"| {mean_losses(rows[-100:])} |")


if __name__ == "__main__":
    main()
