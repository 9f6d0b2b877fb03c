# Sourced by scripts/train_shipped.sh and scripts/train_by_epoch.sh: the synthetic logs of
# the three disjoint splits, made once into "$out/logs" (`occ sim`, "$seconds" s each).
# Needs: out, occ, seconds, per_scenario (training logs per scenario). Sets the arrays
# train_logs (as --log PATH pairs), val_logs and test_logs.

sim() { # scenario seed prefix -> path
    local log="$out/logs/$3_$1_$2.mcap"
    [ -f "$log" ] || "$occ" sim --scenario "$1" --seed "$2" --duration "$seconds" --out "$log" >&2
    echo "$log"
}

mkdir -p "$out/logs"
# Training: seeds 101, 102, ... interleaved over the scenarios, so every epoch sees all three.
train_logs=()
for k in $(seq 0 $((per_scenario - 1))); do
    for s in 0 1 2; do
        scenario=$(echo urban highway parking | cut -d' ' -f$((s + 1)))
        train_logs+=(--log "$(sim "$scenario" $((101 + 3 * k + s)) train)")
    done
done
val_logs=("$(sim urban 201 val)" "$(sim highway 202 val)" "$(sim parking 203 val)")
test_logs=("$(sim urban 301 test)" "$(sim highway 302 test)" "$(sim parking 303 test)")
