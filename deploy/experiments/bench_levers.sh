#!/usr/bin/env bash
# bench_levers.sh BIN_DIR MAIN_BIN_DIR OUT_DIR: issue 44 item 2's side-by-side, on a quiet machine.
# Today's update (the levers off: `learner.fused_batch_norm=false learner.gather_product=false`)
# against the levers on, in the same binary (BIN_DIR), and today's main's own binaries
# (MAIN_BIN_DIR, a release build of the commit before the levers: bench-update only), 3 rounds
# alternated: `learner bench-update` for Classif-CSS+RL and
# EncDec-CSS+RL, one thread (`learner.overlap_next=false`) and the preset's two-thread update, then
# `bench-system --preset cpu --actors 2`. One JSON per run in OUT_DIR; the load before each run too.
set -euo pipefail
bin=$1; main=$2; out=$3; mkdir -p "$out"
off=(--set learner.fused_batch_norm=false --set learner.gather_product=false)
on=(--set learner.fused_batch_norm=true --set learner.gather_product=true)
none=()
for round in 1 2 3; do
  for net in classif-css-rl encdec-css-rl; do
    reps=30; [ $net = encdec-css-rl ] && reps=12
    for overlap in false true; do
      for arm in main off on; do
        if [ $arm = main ]; then b=$main; declare -n levers=none; else b=$bin; declare -n levers=$arm; fi
        echo "$(date +%s) $(cut -d' ' -f1 /proc/loadavg) update $net overlap=$overlap $arm round $round" >> "$out/load.txt"
        "$b/learner" bench-update --threads 1 --reps $reps --set network.name=$net \
          --set learner.overlap_next=$overlap "${levers[@]}" --json > "$out/update-$net-overlap$overlap-$arm-r$round.json"
      done
    done
  done
done
for round in 1 2 3; do
  for arm in off on; do
    b=$bin; declare -n levers=$arm
    echo "$(date +%s) $(cut -d' ' -f1 /proc/loadavg) system $arm round $round" >> "$out/load.txt"
    "$b/bench-system" --preset cpu --actors 2 --inference local --seconds 60 --warmup 20 "${levers[@]}" \
      --json > "$out/system-$arm-r$round.json"
  done
done
