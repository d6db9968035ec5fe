#!/usr/bin/env bash
# run_arm.sh NAME SEED [--set k=v]...: one issue-42 diagnosis run of the cpu preset (plus the changes given)
# at 43 190 updates into runs/NAME (release build; score it with score_run.sh NAME).
set -uo pipefail
cd "$(dirname "$0")/../.."
name=$1; seed=$2; shift 2
start=$(date +%s)
target/release/supervise --run-dir runs/$name --actors 2 --max-updates 43190 --no-progress \
  --set run.seed=$seed --set learner.keep_checkpoints=10 "$@" > runs/$name.supervise.log 2>&1
echo "rc=$? wall=$(( $(date +%s) - start ))s" > runs/$name.done
