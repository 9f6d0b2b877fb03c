#!/usr/bin/env bash
# Trains and evaluates the shipped `cpu` model and its baselines (RESULTS.md):
#   1. synthetic logs: training and validation from disjoint seeds, all three scenarios;
#   2. `occ train` of the three variants (ours, ff, il) through the train graph;
#   3. `occ eval` of each trained model and of the persistence baseline on the validation logs.
# Usage: scripts/train_shipped.sh OUT_DIR [EPOCHS] [LOG_SECONDS]
# Needs the release binaries (`cargo build --release`; OCC_BIN overrides target/release).
# The model committed as models/cpu.onnx is OUT_DIR/ours/model.onnx.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/train_shipped.sh OUT_DIR [EPOCHS] [LOG_SECONDS]}
epochs=${2:-1}
seconds=${3:-20}
bin=${OCC_BIN:-target/release}
occ="$bin/occ"
mkdir -p "$out/logs"

train_logs=()
val_logs=()
for spec in urban:101 highway:102 parking:103 urban:104; do
    log="$out/logs/train_${spec/:/_}.mcap"
    [ -f "$log" ] || "$occ" sim --scenario "${spec%%:*}" --seed "${spec##*:}" --duration "$seconds" --out "$log"
    train_logs+=(--log "$log")
done
for spec in urban:201 highway:202 parking:203; do
    log="$out/logs/val_${spec/:/_}.mcap"
    [ -f "$log" ] || "$occ" sim --scenario "${spec%%:*}" --seed "${spec##*:}" --duration "$seconds" --out "$log"
    val_logs+=("$log")
done

# The variant is the train graph's [node.forecaster] variant.
for variant in ours ff il; do
    graph="$out/train_$variant.toml"
    sed -e "s/^backend = \"trainable\"/backend = \"trainable\"\nvariant = \"$variant\"/" \
        -e "s/prefix = \"occ_train_\"/prefix = \"occ_train_${variant}_\"/" \
        -e "s#recordings/train.mcap#$out/$variant/train.mcap#" deploy/train.toml > "$graph"
    if [ ! -f "$out/$variant/model.onnx" ]; then
        "$occ" train "$graph" "${train_logs[@]}" --out "$out/$variant" --epochs "$epochs" \
            | tee "$out/$variant.train.txt"
    fi
done

for model in ours ff il persistence; do
    path="$out/$model/model.onnx"
    [ "$model" = persistence ] && path=persistence
    "$occ" eval deploy/replay.toml --model "$path" "${val_logs[@]}" \
        --json "$out/eval_$model.json" --figures "$out/figures_$model"
done
