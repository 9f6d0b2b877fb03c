#!/usr/bin/env bash
# Trains one variant epoch by epoch with the shipped recipe (deploy/train.toml, the same
# training logs as scripts/train_shipped.sh), and after every epoch evaluates the model on
# the validation logs and calibrates its thresholds there (`occ calibrate`), so that the
# number of epochs is chosen on validation only. Writes OUT_DIR/VARIANT_e<K>.onnx,
# VARIANT_e<K>_cal.onnx, the trainer's checkpoint VARIANT_e<K>.safetensors (and .adam),
# eval_val_VARIANT_e<K>.json and a line per epoch in
# OUT_DIR/VARIANT_epochs.txt (uncalibrated mean BCE, F1, AP, abs-rel; calibrated mean F1).
# Usage: scripts/train_by_epoch.sh OUT_DIR VARIANT [MAX_EPOCHS] [LOG_SECONDS] [LOGS_PER_SCENARIO] [LR_DECAY_EVERY] [SEED] [COST_WEIGHT]
#   VARIANT: ours, ff, il, or prior (ours with the forecaster's --present-prior, as in
#   scripts/train_shipped.sh). The shipped models (RESULTS.md) are epochs of these runs:
#   cpu.onnx (2026-12-25) `scripts/train_by_epoch.sh runs/prior_cw prior 6`, epoch 6;
#   ours.onnx (2026-12-20) `scripts/train_by_epoch.sh runs/epochs ours 5 20 3 5 0 0.03`,
#   epoch 5; ff.onnx (2026-12-25) `scripts/train_by_epoch.sh runs/ff25 ff 6 20 3 5 0 0.03`,
#   epoch 3 (each the best calibrated validation F1).
#   LOGS_PER_SCENARIO (default 3, seeds 101-109): training logs per scenario, seeds 101 on;
#   at most 33, so that they stay below the validation seeds (201-203).
#   LR_DECAY_EVERY (default 5, deploy/train.toml's schedule): epochs between the learning
#   rate's divisions by 10 (the forecaster's --lr-decay-every).
#   SEED (default 0, the shipped models'): the weight initialisation's seed (--seed).
#   COST_WEIGHT (default deploy/train.toml's, 1e-4 since 2026-12-25, 0.03 before): the
#   planner's loss weight (--cost-weight), against the critic's 1.
# Needs the release binaries (`cargo build --release`; OCC_BIN overrides target/release).
# The logs are scripts/shipped_logs.sh's (the test logs are made too, never evaluated here).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/train_by_epoch.sh OUT_DIR VARIANT [MAX_EPOCHS] [LOG_SECONDS] [LOGS_PER_SCENARIO] [LR_DECAY_EVERY] [SEED] [COST_WEIGHT]}
variant=${2:?usage: scripts/train_by_epoch.sh OUT_DIR VARIANT [MAX_EPOCHS] [LOG_SECONDS] [LOGS_PER_SCENARIO] [LR_DECAY_EVERY] [SEED] [COST_WEIGHT]}
max_epochs=${3:-5}
seconds=${4:-20}
occ="${OCC_BIN:-target/release}/occ"
per_scenario=${5:-3}
decay_every=${6:-5}
seed=${7:-0}
cost_weight=${8:-}
if [ "$per_scenario" -lt 1 ] || [ "$per_scenario" -gt 33 ]; then
    echo "LOGS_PER_SCENARIO must be 1 to 33 (training seeds stay below 201)" >&2
    exit 2
fi
# shellcheck source=scripts/shipped_logs.sh
source scripts/shipped_logs.sh

graph="$out/train_$variant.toml"
method=$variant
extra=""
if [ "$variant" = prior ]; then method=ours; extra=', "--present-prior"'; fi
if ! [[ "$decay_every" =~ ^[0-9]+$ ]]; then
    echo "LR_DECAY_EVERY must be a whole number of epochs (0: never)" >&2
    exit 2
fi
if ! [[ "$seed" =~ ^[0-9]+$ ]]; then
    echo "SEED must be a whole number" >&2
    exit 2
fi
extra="$extra, \"--lr-decay-every\", \"$decay_every\", \"--seed\", \"$seed\""
cost_sed=()
if [ -n "$cost_weight" ]; then
    if ! [[ "$cost_weight" =~ ^[0-9]*\.?[0-9]+([eE]-?[0-9]+)?$ ]]; then
        echo "COST_WEIGHT must be a non-negative number" >&2
        exit 2
    fi
    cost_sed=(-e "s/\"--cost-weight\", \"[0-9.e-]*\"/\"--cost-weight\", \"$cost_weight\"/")
fi
sed -e "s/^backend = \"trainable\"/backend = \"trainable\"\nvariant = \"$method\"/" \
    -e "s/prefix = \"occ_train_\"/prefix = \"occ_train_${variant}_epochs_\"/" \
    -e "s/\"--lr\", \"\([0-9.e-]*\)\"\]/\"--lr\", \"\1\"$extra]/" \
    -e "s#recordings/train.mcap#$out/$variant/train.mcap#" "${cost_sed[@]}" deploy/train.toml > "$graph"
for e in $(seq 1 "$max_epochs"); do
    model="$out/${variant}_e$e.onnx"
    if [ ! -f "$model" ]; then
        resume=()
        [ "$e" -gt 1 ] && resume=(--resume)
        "$occ" train "$graph" "${train_logs[@]}" --out "$out/$variant" --epochs 1 "${resume[@]}" \
            > "$out/${variant}_train_e$e.txt"
        cp "$out/$variant/model.onnx" "$model"
        cp "$out/$variant/checkpoint.safetensors" "$out/${variant}_e$e.safetensors"
        cp "$out/$variant/checkpoint.safetensors.adam" "$out/${variant}_e$e.safetensors.adam"
    fi
    json="$out/eval_val_${variant}_e$e.json"
    [ -f "$json" ] || "$occ" eval deploy/replay.toml --model "$model" "${val_logs[@]}" \
        --json "$json" > "$out/eval_val_${variant}_e$e.txt"
    "$occ" calibrate --model "$model" --eval "$json" --out "$out/${variant}_e${e}_cal.onnx" \
        > "$out/calibrate_${variant}_e$e.txt"
    means=$(grep -a '^ *mean' "$out/eval_val_${variant}_e$e.txt" | head -1)
    cal_f1=$(awk '$1 ~ /^[0-9.]+$/ && NF == 5 {s += $5; n++} END {if (n) printf "%.3f", s / n}' \
        "$out/calibrate_${variant}_e$e.txt")
    echo "epoch $e: $means; calibrated mean f1 $cal_f1" | tee -a "$out/${variant}_epochs.txt"
done
