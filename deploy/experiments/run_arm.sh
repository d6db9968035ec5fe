#!/usr/bin/env bash
# run_arm.sh NAME SEED [--set k=v]...: one issue-42 diagnosis run of the cpu preset (plus the changes given)
# at 43 190 updates (MAX_UPDATES=N for another budget) into runs/NAME (release build; score it with score_run.sh NAME). A checkpoint a
# minute (kept: 24) so that the scoring window, the last fifth of the updates, holds at least 5 even
# on a quiet machine (sessions 19-22 ran with one per 2 minutes, keeping 10: 3-6 in the window).
set -uo pipefail
cd "$(dirname "$0")/../.."
name=$1; seed=$2; shift 2
start=$(date +%s)
target/release/supervise --run-dir runs/$name --actors 2 --max-updates ${MAX_UPDATES:-43190} --no-progress \
  --set run.seed=$seed --set learner.checkpoint_minutes=1 --set learner.keep_checkpoints=24 "$@" > runs/$name.supervise.log 2>&1
echo "rc=$? wall=$(( $(date +%s) - start ))s" > runs/$name.done
