#!/usr/bin/env bash
# Trains and evaluates the shipped `cpu` model and its baselines (RESULTS.md):
#   1. synthetic logs from three disjoint seed ranges, all three scenarios in each:
#      training 1xx, validation 2xx (the only logs anything was chosen on), test 3xx
#      (held out: reported, never looked at before the recipe was fixed);
#   2. `occ train` of the three variants (ours, ff, il) through the train graph, the
#      same recipe for each (deploy/train.toml: lr, batch, loss weights);
#   3. `occ eval` of each trained model and of the persistence baseline on the
#      validation and on the test logs (tables, figures, the per-horizon chart);
#   4. `occ calibrate` of each model's decision thresholds on its validation report,
#      and `occ eval` of the calibrated model (`VARIANT_cal`) on both splits.
# Usage: scripts/train_shipped.sh OUT_DIR [EPOCHS] [LOG_SECONDS] [TRAIN_LOGS_PER_SCENARIO] [VARIANTS]
# Needs the release binaries (`cargo build --release`; OCC_BIN overrides target/release).
# The models committed in deploy/models/ from this script (2026-12-17, 2 epochs) are:
# cpu.onnx = OUT_DIR/prior/model.onnx, il.onnx = OUT_DIR/il/model.onnx and cpu_cal.onnx =
# OUT_DIR/prior/model_cal.onnx. ours.onnx and ours_cal.onnx were retrained on 2026-12-20,
# ff.onnx on 2026-12-25 (its loss over every traversed cell), with scripts/train_by_epoch.sh
# (chosen on validation; RESULTS.md); cpu.onnx and cpu_cal.onnx on 2026-12-25.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/train_shipped.sh OUT_DIR [EPOCHS] [LOG_SECONDS] [TRAIN_LOGS_PER_SCENARIO] [VARIANTS]}
epochs=${2:-2}
seconds=${3:-20}
per_scenario=${4:-3}
variants=${5:-ours prior ff il}
bin=${OCC_BIN:-target/release}
occ="$bin/occ"
# shellcheck source=scripts/shipped_logs.sh
source scripts/shipped_logs.sh

# The variant is the train graph's [node.forecaster] variant; `prior` is `ours` with occ's
# present-occupancy prior (the forecaster's --present-prior).
for variant in $variants; do
    graph="$out/train_$variant.toml"
    method=$variant
    extra=""
    if [ "$variant" = prior ]; then method=ours; extra=', "--present-prior"'; fi
    sed -e "s/^backend = \"trainable\"/backend = \"trainable\"\nvariant = \"$method\"/" \
        -e "s/prefix = \"occ_train_\"/prefix = \"occ_train_${variant}_\"/" \
        -e "s/\"--lr\", \"\([0-9.e-]*\)\"\]/\"--lr\", \"\1\"$extra]/" \
        -e "s#recordings/train.mcap#$out/$variant/train.mcap#" deploy/train.toml > "$graph"
    if [ ! -f "$out/$variant/model.onnx" ]; then
        "$occ" train "$graph" "${train_logs[@]}" --out "$out/$variant" --epochs "$epochs" \
            | tee "$out/$variant.train.txt"
    fi
done

for split in val test; do
    if [ "$split" = val ]; then logs=("${val_logs[@]}"); else logs=("${test_logs[@]}"); fi
    for model in $variants persistence; do
        path="$out/$model/model.onnx"
        [ "$model" = persistence ] && path=persistence
        [ -f "$out/eval_${split}_$model.json" ] && continue
        "$occ" eval deploy/replay.toml --model "$path" "${logs[@]}" \
            --json "$out/eval_${split}_$model.json" --figures "$out/figures_${split}_$model"
    done
done

# Decision thresholds per horizon, chosen on the validation report only (occ calibrate),
# then the calibrated models on both splits.
for variant in $variants; do
    cal="$out/$variant/model_cal.onnx"
    [ -f "$cal" ] || "$occ" calibrate --model "$out/$variant/model.onnx" \
        --eval "$out/eval_val_$variant.json" --out "$cal" | tee "$out/$variant.calibrate.txt"
    for split in val test; do
        if [ "$split" = val ]; then logs=("${val_logs[@]}"); else logs=("${test_logs[@]}"); fi
        [ -f "$out/eval_${split}_${variant}_cal.json" ] && continue
        "$occ" eval deploy/replay.toml --model "$cal" "${logs[@]}" \
            --json "$out/eval_${split}_${variant}_cal.json" --figures "$out/figures_${split}_${variant}_cal"
    done
done
