#!/usr/bin/env bash
# score_run.sh NAME: the issue-42 score of runs/NAME and its files into models/dev/NAME.
# Rule (session 22, fixed in updates because checkpoints are written by wall time): every checkpoint
# in the last fifth of the run's updates (>= 0.8 x the final count), 100 trials of each validation
# seed, plain greedy, the three oracles paired. The older rule (the last 5 checkpoints) is kept
# beside it in score.json wherever those checkpoints were evaluated.
set -euo pipefail
cd "$(dirname "$0")/../.."
name=$1; run=runs/$name; dest=models/dev/$name
mkdir -p $dest/evaluations $dest/checkpoints $dest/metrics
all=$(ls -d $run/checkpoints/ckpt-* | sort)
final=$(basename $(echo "$all" | tail -1) | sed 's/ckpt-0*//')
from=$(( final * 4 / 5 ))
for c in $all; do
  u=$(basename $c | sed 's/ckpt-0*//')
  [ "$u" -ge "$from" ] || continue
  for seed in 1000000 3000000; do
    out=$dest/evaluations/$(basename $c)-s$seed.json
    [ -f $out ] && continue
    target/release/actor evaluate --checkpoint $c --trials 100 --seed $seed \
      --policies rl,greedy,greedy_authors,greedy_first --no-lookahead --processes 2 --json > $out.partial
    mv $out.partial $out
  done
  [ -d $dest/checkpoints/$(basename $c) ] || cp -a $c $dest/checkpoints/
done
cp $run/config.toml $dest/; cp $run/metrics/*.csv $dest/metrics/; cp $run/provenance.json $dest/ 2>/dev/null || true
python3 deploy/experiments/score.py "$dest"
