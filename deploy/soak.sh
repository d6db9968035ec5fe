#!/usr/bin/env bash
# Soak test of pointseek's crash recovery (not run in CI): trains with N actors for M minutes and
# SIGKILLs a random role K times (actor, learner, replay server or the supervisor itself; with
# --inference central also the inference service; with --bridge also either host's bridge), at
# seeded random moments. The supervisor restarts what dies; a killed supervisor is resumed with
# --resume. --bridge adds an actor host on loopback (a second supervisor and run directory, its
# --remote-actors actors sending through the two bridges over Zenoh). At the end it stops the run
# and prints the kills by role, the restarts, the downtime of each restart, the data lost
# (transitions a replay server had inserted after its last snapshot; the remote host's transitions
# lost on the wire), and the checks: exit 0, every episode number exactly once, the learner's
# updates increasing, no more lost per replay kill than its inserts of one snapshot interval (plus
# a second), no more lost on the wire than the flow-control window per bridge kill, no iceoryx2
# service of the run left.
#
#   deploy/soak.sh --minutes M --kills K [--actors N] [--seed S] [--run-dir DIR]
#                  [--inference central] [--bridge [--remote-actors R]] [--profile release|dev]
#                  [--set key=value]...
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

minutes=20; kills=10; actors=8; seed=1; run_dir=""; sets=(); inference=local; bridge=0; remote_actors=2; profile=release
usage() { sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; }
need() { [ $# -ge 2 ] && [ -n "$2" ] || { echo "soak.sh: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
  case "$1" in
    --minutes) need "$@"; minutes=$2; shift 2 ;;
    --kills) need "$@"; kills=$2; shift 2 ;;
    --actors) need "$@"; actors=$2; shift 2 ;;
    --seed) need "$@"; seed=$2; shift 2 ;;
    --run-dir) need "$@"; run_dir=$2; shift 2 ;;
    --set) need "$@"; sets+=(--set "$2"); shift 2 ;;
    --inference) need "$@"; inference=$2; shift 2 ;;
    --bridge) bridge=1; shift ;;
    --remote-actors) need "$@"; remote_actors=$2; shift 2 ;;
    --profile) need "$@"; profile=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "soak.sh: unknown argument '$1'" >&2; usage >&2; exit 2 ;;
  esac
done
case "$profile" in release|dev) ;; *) echo "soak.sh: --profile must be release or dev, not '$profile'" >&2; exit 2 ;; esac
case "$inference" in local|central) ;; *) echo "soak.sh: --inference must be local or central, not '$inference'" >&2; exit 2 ;; esac
for v in minutes kills actors seed remote_actors; do
  [[ "${!v}" =~ ^[0-9]+$ ]] || { echo "soak.sh: --$v must be a whole number, not '${!v}'" >&2; exit 2; }
done
[ "$minutes" -ge 2 ] || { echo "soak.sh: --minutes must be at least 2" >&2; exit 2; }
[ "$actors" -ge 1 ] || { echo "soak.sh: --actors must be at least 1" >&2; exit 2; }

deploy/bootstrap.sh >/dev/null
echo "soak.sh: building the $profile binaries" >&2
cargo build --profile "$profile" --locked --workspace --bins
bin=target/$([ "$profile" = dev ] && echo debug || echo release)
[ -n "$run_dir" ] || run_dir="runs/soak-$(date -u +%Y%m%d-%H%M%S)"
run_dir=${run_dir%/}
[ ! -e "$run_dir/config.toml" ] || { echo "soak.sh: $run_dir already holds a run" >&2; exit 2; }
mkdir -p "$run_dir"
roles="actor learner replay supervisor"
base_sets=("${sets[@]}") # the actor host's (central inference serves the learner host only)
[ "$inference" = central ] && { sets+=(--set actors.inference=central); roles="$roles inference"; }
remote_dir=""; remote_pid=""
if [ "$bridge" = 1 ]; then
  # Both hosts on loopback: the learner host listens on a free port, the actor host connects.
  port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  ns="soak-$$"
  remote_dir="$run_dir-actorhost"
  [ ! -e "$remote_dir/config.toml" ] || { echo "soak.sh: $remote_dir already holds a run" >&2; exit 2; }
  zenoh_common=(--set transport.kind=zenoh --set "transport.namespace=$ns")
  remote_sets=("${base_sets[@]}" "${zenoh_common[@]}" --set "transport.connect=[\"tcp/127.0.0.1:$port\"]" --set transport.host=soak-actorhost)
  sets+=("${zenoh_common[@]}" --set "transport.listen=[\"tcp/127.0.0.1:$port\"]" --set transport.host=soak-learner)
  roles="$roles bridge remote-bridge"
fi
soak_log="$run_dir/soak.log"
: >"$soak_log"
say() { echo "[soak $(date -u +%H:%M:%S)] $*" | tee -a "$soak_log" >&2; }

sup_pid=""
start_supervisor() { # args...
  "$bin/supervise" --no-progress "$@" >>"$run_dir/supervise.out" 2>&1 &
  sup_pid=$!
}
ready_pid() { cat "$run_dir/ready/$1" 2>/dev/null | tr -d '[:space:]' || true; }
wait_ready() { # name old_pid timeout_s -> prints seconds waited, fails on timeout
  local name=$1 old=$2 t0 now
  t0=$(date +%s.%N)
  while :; do
    local p; p=$(ready_pid "$name")
    if [ -n "$p" ] && [ "$p" != "$old" ] && kill -0 "$p" 2>/dev/null; then break; fi
    now=$(date +%s.%N)
    if awk -v a="$t0" -v b="$now" -v t="$3" 'BEGIN{exit !(b-a>t)}'; then return 1; fi
    sleep 0.2
  done
  awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN{printf "%.1f", b-a}'
}
cleanup() {
  if [ -n "$remote_pid" ] && kill -0 "$remote_pid" 2>/dev/null; then kill -TERM "$remote_pid"; wait "$remote_pid" || true; fi
  if [ -n "$sup_pid" ] && kill -0 "$sup_pid" 2>/dev/null; then kill -TERM "$sup_pid"; wait "$sup_pid" || true; fi
}
# The window a bridge kill may lose on the wire, and how often the replay server snapshots.
window=$( (grep -o 'transport.window=[0-9]*' <<<"${sets[*]}" || true) | cut -d= -f2 | tail -1); window=${window:-256}
snapshot_s=$( (grep -o 'replay.snapshot_interval_s=[0-9.]*' <<<"${sets[*]}" || true) | cut -d= -f2 | tail -1)
replay_kills_over=0
remote_lost() { # transitions of the actor host lost on the wire, as the learner host's bridge counts them
  python3 -c 'import json,sys; d=json.load(open(sys.argv[1])); print(sum(h.get("lost",0) for h in d.get("hosts",[])))' \
    "$run_dir/bridge/hosts.json" 2>/dev/null || echo 0
}
trap cleanup EXIT

# What is in shared memory before the run (to find what it leaves).
shm_before=$(ls /dev/shm 2>/dev/null | sort)

# A fresh run; every later start resumes it.
start_supervisor --actors "$actors" --run-dir "$run_dir" "${sets[@]}"
say "run directory $run_dir, supervisor pid $sup_pid, $actors actors, $kills kills in $minutes minutes, seed $seed, roles: $roles"
wait_ready learner "" 600 >/dev/null || { say "the learner never became ready (see $run_dir/logs)"; exit 1; }
[ -n "$snapshot_s" ] || snapshot_s=$(awk -F' = ' '/^snapshot_interval_s/ {print $2; exit}' "$run_dir/config.toml")
if [ "$bridge" = 1 ]; then
  "$bin/supervise" --no-progress --actors "$remote_actors" --run-dir "$remote_dir" "${remote_sets[@]}" >>"$run_dir/supervise-actorhost.out" 2>&1 &
  remote_pid=$!
  say "actor host: run directory $remote_dir, supervisor pid $remote_pid, $remote_actors actors, connecting to 127.0.0.1:$port"
fi
t_start=$(date +%s)
total=$((minutes * 60))

# Seeded kill plan: K moments spread over the run (none in the first or last minute), K roles.
mapfile -t plan < <(awk -v k="$kills" -v total="$total" -v seed="$seed" -v n="$actors" -v roles_list="$roles" 'BEGIN {
  srand(seed); r = split(roles_list, roles, " ");
  span = total - 120; if (span < 1) span = 1;
  for (i = 1; i <= k; i++) printf "%d %s %d\n", 60 + int(rand() * span), roles[1 + int(rand() * r)], int(rand() * n)
}' | sort -n)

declare -A kills_by_role=()
lost_total=0
for entry in "${plan[@]}"; do
  read -r at role actor <<<"$entry"
  now=$(( $(date +%s) - t_start ))
  [ "$at" -gt "$now" ] && sleep $((at - now))
  kills_by_role[$role]=$(( ${kills_by_role[$role]:-0} + 1 ))
  case "$role" in
    actor|learner|replay|inference|bridge|remote-bridge)
      name=$role; [ "$role" = actor ] && name="actor-$actor"
      rd=$run_dir; [ "$role" = remote-bridge ] && { rd=$remote_dir; name=bridge; }
      pid=$(cat "$rd/ready/$name" 2>/dev/null | tr -d '[:space:]' || true)
      if [ -z "$pid" ] || ! kill -0 "$pid" 2>/dev/null; then say "t=${now}s: $name is not running (still restarting?), kill skipped"; continue; fi
      before=""
      if [ "$role" = replay ]; then
        before=$("$bin/replay" stats --json --run-dir "$run_dir" 2>/dev/null | awk -F'[:,]' '/"inserts_total"/{gsub(/ /,"",$2); print $2}')
        rate=$("$bin/replay" stats --json --run-dir "$run_dir" 2>/dev/null | awk -F'[:,]' '/"inserts_per_s"/{gsub(/ /,"",$2); print $2}')
        restores_before=$(grep -c "restored replay snapshot\|starting with an EMPTY table" "$run_dir/logs/replay.log" || true)
      fi
      if [ "$role" = bridge ] || [ "$role" = remote-bridge ]; then lost_before=$(remote_lost); fi
      kill -KILL "$pid"
      say "t=${at}s: kill -9 $role (pid $pid)"
      t_kill=$(date +%s.%N)
      while :; do
        p=$(cat "$rd/ready/$name" 2>/dev/null | tr -d '[:space:]' || true)
        if [ -n "$p" ] && [ "$p" != "$pid" ] && kill -0 "$p" 2>/dev/null; then
          say "  $role back (ready) after $(awk -v a="$t_kill" -v b="$(date +%s.%N)" 'BEGIN{printf "%.1f", b-a}')s"; break
        fi
        if awk -v a="$t_kill" -v b="$(date +%s.%N)" 'BEGIN{exit !(b-a>600)}'; then say "  $role did not come back within 600 s"; break; fi
        sleep 0.2
      done
      if [ "$role" = bridge ] || [ "$role" = remote-bridge ]; then
        sleep 5
        l=$(( $(remote_lost) - lost_before ))
        # The window in flight, plus (a learner-host kill) what arrived after its last hosts.json
        # write, once a second: up to a second of the run's inserts.
        rate=$("$bin/replay" stats --json --run-dir "$run_dir" 2>/dev/null | awk -F'[:,]' '/"inserts_per_s"/{gsub(/ /,"",$2); print $2}')
        allowed=$(awk -v w="$window" -v r="${rate:-0}" 'BEGIN{printf "%d", w + r + 1}')
        say "  remote transitions lost on the wire across this kill: $l (the window and a second of inserts allow $allowed)"
        [ "$l" -le "$allowed" ] || bridge_over=$(( ${bridge_over:-0} + 1 ))
      fi
      if [ "$role" = replay ]; then
        line=$(grep "restored replay snapshot\|starting with an EMPTY table" "$run_dir/logs/replay.log" | sed -n "$((restores_before + 1))p")
        restored=$(echo "$line" | grep -o 'inserts=[0-9]*' | cut -d= -f2 || true)
        [ -n "$restored" ] || restored=0
        lost=$(( ${before:-0} > restored ? ${before:-0} - restored : 0 ))
        lost_total=$((lost_total + lost))
        allowed=$(awk -v r="${rate:-0}" -v s="$snapshot_s" 'BEGIN{printf "%d", r * (s + 1) + 1}')
        # (No periodic snapshots, replay.snapshot_interval_s = 0: a kill loses all, by design.)
        if awk -v s="$snapshot_s" 'BEGIN{exit !(s > 0)}' && [ "$lost" -gt "$allowed" ]; then replay_kills_over=$((replay_kills_over + 1)); fi
        say "  replay had ${before:-?} inserts when killed; its last snapshot held $restored: $lost transitions lost (one snapshot interval at ${rate:-?}/s allows $allowed)"
      fi
      ;;
    supervisor)
      children=$(for f in "$run_dir"/ready/*; do cat "$f" 2>/dev/null; done | tr '\n' ' ')
      kill -KILL "$sup_pid"; wait "$sup_pid" 2>/dev/null || true
      t0=$(date +%s.%N)
      say "t=${at}s: kill -9 supervisor (pid $sup_pid); its children: $children"
      while :; do
        left=""; for p in $children; do if [ -e "/proc/$p" ] && ! grep -q '^[^)]*) Z' "/proc/$p/stat" 2>/dev/null; then left="$left $p"; fi; done
        [ -z "$left" ] && break
        if awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN{exit !(b-a>60)}'; then say "  children still alive 60 s later:$left"; break; fi
        sleep 0.2
      done
      say "  every child gone $(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN{printf "%.1f", b-a}') s after the supervisor"
      old=$(ready_pid learner)
      start_supervisor --resume "$run_dir" --actors "$actors"
      if secs=$(wait_ready learner "$old" 600); then
        down=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN{printf "%.1f", b-a}')
        say "  resumed (supervisor pid $sup_pid): learner ready ${secs}s after the relaunch, ${down}s after the kill"
        echo "$(date +%s),supervisor,SIGKILL,resume,$down" >>"$run_dir/soak-resumes.csv"
      else
        say "  the resumed run did not become ready within 600 s"
      fi
      ;;
  esac
done
now=$(( $(date +%s) - t_start ))
[ "$now" -lt "$total" ] && sleep $((total - now))

say "stopping the run"
remote_code=0
if [ -n "$remote_pid" ]; then
  kill -TERM "$remote_pid" 2>/dev/null || true # it may have ended (and been reaped) already
  set +e; wait "$remote_pid"; remote_code=$?; set -e
  remote_pid=""
fi
kill -TERM "$sup_pid"
set +e; wait "$sup_pid"; code=$?; set -e
sup_pid=""

# ---- report -----------------------------------------------------------------------------------
fail=0
check() { if [ "$1" = ok ]; then echo "  PASS  $2"; else echo "  FAIL  $2"; fail=1; fi; }
echo
echo "== soak report: $run_dir ($minutes min, $actors actors, seed $seed)"
echo "kills by role:"
for r in $roles; do echo "  $r: ${kills_by_role[$r]:-0}"; done
echo "restarts (logs/restarts.csv, seconds until ready again):"
if [ -f "$run_dir/logs/restarts.csv" ]; then
  awk -F, 'NR>1 { printf "  %-10s exit %-28s downtime %6.1f s\n", $2, $3, $5; n++; s+=$5; if ($5>m) m=$5 }
           END { printf "  %d restarts, mean downtime %.1f s, max %.1f s\n", n, (n? s/n : 0), m }' "$run_dir/logs/restarts.csv"
else echo "  none"; fi
if [ -f "$run_dir/soak-resumes.csv" ]; then
  awk -F, '{ printf "  supervisor resumed, downtime %6.1f s (kill to learner ready)\n", $5 }' "$run_dir/soak-resumes.csv"
fi
echo "data lost (transitions inserted after the last snapshot of a killed replay server): $lost_total"
[ "$bridge" = 1 ] && echo "remote transitions lost on the wire (learner host's count): $(remote_lost)"
echo "checks:"
check "$([ "$code" = 0 ] && echo ok)" "the final supervisor exited 0 (got $code)"
check "$([ "$replay_kills_over" = 0 ] && echo ok)" "no replay kill lost more than one snapshot interval's inserts ($replay_kills_over did)"
if [ "$bridge" = 1 ]; then
  check "$([ "$remote_code" = 0 ] && echo ok)" "the actor host's supervisor exited 0 (got $remote_code)"
  check "$([ "${bridge_over:-0}" = 0 ] && echo ok)" "no bridge kill lost more than the window ($window) and a second of inserts on the wire (${bridge_over:-0} did)"
fi
eps="$run_dir/metrics/episodes.csv"
n=$(awk 'NR>1' "$eps" | wc -l)
dups=$(awk -F, 'NR>1 { c[$1]++ } END { d=0; for (k in c) if (c[k]>1) d++; print d }' "$eps")
exact=$(awk -F, 'NR>1 { if ($1 != NR-2) bad++ } END { print bad+0 }' "$eps")
check "$([ "$n" -gt 0 ] && [ "$dups" = 0 ] && [ "$exact" = 0 ] && echo ok)" "episodes.csv: $n rows, episode numbers 0..$((n - 1)) exactly once in order ($dups duplicated, $exact out of place)"
own=$(awk -F, 'NR>1 { if ($3 != next_[$2]+0) bad++; next_[$2] = $3 + 1 } END { print bad+0 }' "$eps")
check "$([ "$own" = 0 ] && echo ok)" "each actor's own episodes continue across its restarts ($own out of order)"
mono=$(awk -F, 'NR>1 { if (NR>2 && $1 <= prev) bad++; prev=$1 } END { print bad+0 }' "$run_dir/metrics/learner.csv")
rows=$(awk 'NR>1' "$run_dir/metrics/learner.csv" | wc -l)
check "$([ "$mono" = 0 ] && [ "$rows" -gt 0 ] && echo ok)" "learner.csv: update column increasing over $rows rows ($mono violations)"
prefix=$(awk -F'"' '/^service_prefix/ {print $2}' "$run_dir/config.toml")-$(basename "$run_dir" | tr -c 'A-Za-z0-9_\n-' '_')
# iceoryx2 names its /dev/shm segments by hash; its service descriptions (under /tmp/iceoryx2-<uid>, the per-user root of transport::user_root) carry
# the names.
services=$(grep -rl -- "$prefix" "/tmp/iceoryx2-$(id -u)/services" 2>/dev/null | wc -l || true)
# New /dev/shm entries that no live process maps are leftovers (other runs on the machine map theirs).
shm_new=0
for f in $(comm -13 <(echo "$shm_before") <(ls /dev/shm 2>/dev/null | sort) | grep -v 'global_mgmt$'); do
  grep -qs -- "/dev/shm/$f" /proc/[0-9]*/maps || shm_new=$((shm_new + 1))
done
check "$([ "$services" = 0 ] && [ "$shm_new" = 0 ] && echo ok)" "nothing of the run left in shared memory ($services iceoryx2 services named $prefix*, $shm_new new /dev/shm entries mapped by no process)"
strays=$(pgrep -f -- "(replay serve|learner (train|infer)|actor run|bridge run|supervise).*(--run-dir|--resume) $run_dir" | wc -l || true)
if [ -n "$remote_dir" ]; then
  strays=$((strays + $(pgrep -f -- "(actor run|bridge run|supervise).*--run-dir $remote_dir" | wc -l || true)))
fi
check "$([ "$strays" = 0 ] && echo ok)" "no process of the run left ($strays)"
exit $fail
