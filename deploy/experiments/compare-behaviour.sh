#!/usr/bin/env bash
# compare-behaviour.sh OLD_BIN_DIR NEW_BIN_DIR CHECKPOINT: a refactor's "behaviour unchanged" check
# (issue 46 item 9). Runs `actor simulate` (greedy and random), `actor evaluate` (every policy, 10
# trials) and a 4-episode training run with both builds, and compares them once timing and
# provenance fields are stripped (episodes.csv: its first 4 rows without epsilon and policy_version,
# which say when weights arrived, not what was simulated). Exits non-zero when anything differs.
set -euo pipefail
[ $# -eq 3 ] || { sed -n '2,6p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
old=$(realpath "$1"); new=$(realpath "$2"); ck=$(realpath "$3")
here=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
cd "$work"
for v in old new; do
  b=$old; [ $v = new ] && b=$new
  "$b/actor" simulate --policy greedy --episodes 5 --seed 7 --json > sim-greedy-$v.json 2>/dev/null
  "$b/actor" simulate --policy random --episodes 5 --seed 7 --json > sim-random-$v.json 2>/dev/null
  "$b/actor" evaluate --checkpoint "$ck" --trials 10 --seed 1000000 \
    --policies rl,greedy,greedy_authors,greedy_first,random --processes 1 --json > eval-$v.json 2>/dev/null
  timeout 600 "$b/supervise" --run-dir run-$v --actors 1 --max-episodes 4 --set run.seed=5 --no-progress > /dev/null 2>&1
  head -5 run-$v/metrics/episodes.csv | cut -d, -f1-6,9- > episodes-$v.csv
done
status=0
for f in sim-greedy sim-random eval; do python3 "$here/same_json.py" $f-old.json $f-new.json | grep -q ' identical ' || status=1; python3 "$here/same_json.py" $f-old.json $f-new.json; done
if cmp -s episodes-old.csv episodes-new.csv; then echo "episodes.csv (first rows, without epsilon and policy_version): identical ($(($(wc -l < episodes-new.csv) - 1)) rows)"; else echo "episodes.csv: DIFFERENT"; diff episodes-old.csv episodes-new.csv || true; status=1; fi
exit $status
