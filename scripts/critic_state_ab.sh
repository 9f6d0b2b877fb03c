#!/bin/bash
set -u
# A/B: lock-step occ eval, the binaries before (f610e7d) and after the critic's state dir
# usage: LOG=LOG.mcap OLD=DIR [OUT=DIR] scripts/critic_state_ab.sh   (from the repository root)
LOG=${LOG:?the log to evaluate}
for i in 1 2 3; do
  for v in old new; do
    if [ $v = old ]; then B=${OLD:?the folder of the binaries before}; else B=target/release; fi
    s=$(date +%s.%N)
    $B/occ eval deploy/replay.toml --model persistence $LOG --json ${OUT:-/tmp}/$v-$i.json > ${OUT:-/tmp}/$v-$i.out 2>&1
    rc=$?
    e=$(date +%s.%N)
    echo "$v $i rc=$rc wall_s=$(python3 -c "print(round($e - $s, 2))")"
  done
done
