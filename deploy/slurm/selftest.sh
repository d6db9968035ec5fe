#!/usr/bin/env bash
# Runs the Slurm launchers for real on a single-node Slurm started on this machine: installs
# slurm-wlm and munge (Debian) when missing, starts munged, slurmctld and slurmd with a throw-away
# slurm.conf, submits a learner job and a one-task actor-host array with deploy/slurm/submit.sh
# (a tiny config), waits until the learner has made updates with transitions from the remote host
# counted by its bridge, then cancels the jobs and stops Slurm. Needs root.
#
#   deploy/slurm/selftest.sh [--timeout SECONDS]   (default 600)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
timeout=600
[ "${1:-}" = --timeout ] && timeout=$2
[ "$(id -u)" = 0 ] || { echo "selftest: needs root (it starts slurmctld, slurmd and munged)" >&2; exit 2; }
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  DEBIAN_FRONTEND=noninteractive apt-get install -y slurm-wlm munge >/dev/null
fi
cargo build --release --locked --workspace --bins   # the jobs' launch.sh then finds them fresh
work=$(mktemp -d /tmp/pointseek-slurm-XXXXXX)
node=$(hostname -s)
munged_pid=""
# Every process of this test, by pid: the daemons it started (their pid files) and, before they go,
# all their descendants (the jobs' steps, launch.sh, the supervisors and their children). Nothing
# is matched by name or command line, so no other process on the machine is touched.
descendants() {
  local p
  for p in $(ps -o pid= --ppid "$1" 2>/dev/null); do
    echo "$p"
    descendants "$p"
  done
}
ours() {
  local f p
  for f in "$work/slurmctld.pid" "$work/slurmd.pid"; do
    p=$(cat "$f" 2>/dev/null || true)
    [[ "$p" =~ ^[0-9]+$ ]] || continue
    descendants "$p"
    echo "$p"
  done
  [ -n "$munged_pid" ] && echo "$munged_pid"
  return 0
}
cleanup() {
  # Cancel the jobs (SIGTERM: each host stops cleanly; the throw-away cluster runs only this
  # test's jobs), wait until Slurm has none, then stop what this test started, by pid.
  scancel --quiet --full --user=root 2>/dev/null || true
  for _ in $(seq 60); do [ -z "$(squeue -h 2>/dev/null)" ] && break; sleep 1; done
  local pids
  pids=$(ours | sort -u)
  if [ -n "$pids" ]; then
    kill -TERM $pids 2>/dev/null || true
    for _ in $(seq 10); do
      alive=""
      for p in $pids; do kill -0 "$p" 2>/dev/null && alive="$alive $p"; done
      [ -z "$alive" ] && break
      sleep 1
    done
    [ -n "$alive" ] && kill -KILL $alive 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT
# munge: a key of its own unless one exists, and the daemon as its usual user.
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
  chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
fi
mkdir -p /run/munge && chown munge:munge /run/munge
if ! pgrep -x munged >/dev/null; then
  runuser -u munge -- /usr/sbin/munged
  munged_pid=$(cat /run/munge/munged.pid 2>/dev/null || true)
  [[ "$munged_pid" =~ ^[0-9]+$ ]] || munged_pid=""
fi
mkdir -p "$work/state" "$work/spool" "$work/shared"
cat > "$work/slurm.conf" <<CONF
ClusterName=pointseek-selftest
SlurmctldHost=$node(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
SlurmctldPort=16817
SlurmdPort=16818
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
NodeName=$node NodeAddr=127.0.0.1 CPUs=$(nproc) RealMemory=1000 State=UNKNOWN
PartitionName=selftest Nodes=$node Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
CONF
export SLURM_CONF="$work/slurm.conf"
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
deadline=$(( $(date +%s) + 60 ))
until sinfo -h -o %T 2>/dev/null | grep -qE 'idle|mixed'; do
  [ "$(date +%s)" -lt "$deadline" ] || { echo "selftest: the Slurm node never became idle:" >&2; tail -n 20 "$work"/slurm*.log >&2; exit 1; }
  sleep 1
done
echo "selftest: single-node Slurm up ($(sinfo -h -o '%P %D %T'))" >&2
tiny="--set sensor.width=16 --set sensor.height=12 --set cloud.max_points=64 --set cloud.voxel=0.6 --set reward.labels=oracle
 --set network.features=16 --set network.stage_points=[64,16,4] --set network.knn=8
 --set network.transformers_per_stage=1 --set network.tail_hidden=16 --set network.atoms=11 --set network.v_max=60
 --set env.episode_steps=20 --set rainbow.batch_size=8 --set rainbow.n_step=2 --set replay.capacity=4000
 --set replay.min_size=64 --set learner.publish_every=10 --set learner.log_every=10 --set actors.weight_poll_steps=5"
export PS_SHARED="$work/shared" PS_ADDR=127.0.0.1 PS_PORT=17447
deploy/slurm/submit.sh --hosts 1 --actors-per-host 1 --learner-actors 1 -- $tiny
deadline=$(( $(date +%s) + timeout ))
while :; do
  hosts=$(ls "$work"/shared/learner-*/bridge/hosts.json 2>/dev/null | head -1 || true)
  csv=$(ls "$work"/shared/learner-*/metrics/learner.csv 2>/dev/null | head -1 || true)
  updates=0; forwarded=0
  [ -n "$csv" ] && updates=$(tail -1 "$csv" | cut -d, -f1 | grep -E '^[0-9]+$' || echo 0)
  [ -n "$hosts" ] && forwarded=$(python3 -c "import json,sys; print(sum(h['forwarded'] for h in json.load(open(sys.argv[1]))['hosts']))" "$hosts" 2>/dev/null || echo 0)
  if [ "$updates" -ge 100 ] && [ "$forwarded" -ge 100 ]; then
    echo "selftest: $updates learner updates, $forwarded transitions forwarded from the actor-host array task" >&2
    squeue -h -o '%i %j %T' >&2
    # Secrets: no CA key on the shared disk, and the actor task took its own files off it.
    keys=$(find "$work/shared" -name ca.key 2>/dev/null | wc -l)
    left=$(find "$work/shared" -path '*/secrets-*/actor-*' -name '*.password' 2>/dev/null | wc -l)
    [ "$keys" = 0 ] || { echo "selftest: failed: a CA key is on the shared disk" >&2; exit 1; }
    [ "$left" = 0 ] || { echo "selftest: failed: the actor host's password is still on the shared disk" >&2; exit 1; }
    # Cancelled, both jobs remove what they made there.
    scancel --quiet --full --user=root 2>/dev/null || true
    for _ in $(seq 60); do [ -z "$(squeue -h 2>/dev/null)" ] && break; sleep 1; done
    sleep 2
    rest=$(ls -d "$work"/shared/secrets-* "$work"/shared/*.locator 2>/dev/null || true)
    [ -z "$rest" ] || { echo "selftest: failed: left on the shared disk after the jobs ended: $rest" >&2; exit 1; }
    echo "selftest: passed (no CA key shared, the actor host's secrets taken off the shared disk, nothing left after scancel)" >&2
    exit 0
  fi
  if [ "$(date +%s)" -ge "$deadline" ]; then
    echo "selftest: failed: after $timeout s, $updates updates and $forwarded remote transitions" >&2
    squeue >&2 || true; tail -n 30 "$work"/shared/*.out "$work"/slurm*.log >&2 || true
    exit 1
  fi
  sleep 5
done
