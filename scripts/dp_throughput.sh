#!/usr/bin/env bash
# Data-parallel training throughput: one worker against `--workers 2` on the same two logs,
# alternated three times (BENCHMARKS.md, "Data-parallel training").
# scripts/dp_throughput.sh LOG_DIR OUT_DIR   (LOG_DIR holds train_urban_101/104.mcap,
# made by scripts/shipped_logs.sh)
set -euo pipefail
logs=$1
out=$2
cd "$(dirname "$0")/.."
mkdir -p "$out"
for k in 1 2 3; do
    for w in 1 2; do
        rm -rf "$out/w${w}_$k"
        /usr/bin/time -f "workers $w run $k: %e s" ./target/release/occ train deploy/train.toml \
            --log "$logs/train_urban_101.mcap" "$logs/train_urban_104.mcap" \
            --out "$out/w${w}_$k" --workers "$w" > "$out/w${w}_$k.txt" 2> "$out/w${w}_$k.err"
        tail -1 "$out/w${w}_$k.err"
    done
done
