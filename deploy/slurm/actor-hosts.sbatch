#!/usr/bin/env bash
#SBATCH --job-name=pointseek-actors
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --output=pointseek-actors-%A-%a.out
# One actor host of a multi-host pointseek run per array task: it waits for the learner job's
# locator file, then runs N actors and the bridge that connects them to the learner host.
# Submitted by deploy/slurm/submit.sh as an array (--array=0-K-1), after the learner job started.
#
# Environment: PS_SHARED (required, as for learner.sbatch), PS_LEARNER_JOB (the learner job's
# id, set by submit.sh: its locator is PS_SHARED/learner-<id>.locator), PS_ACTORS (actors per
# host, default 8), PS_ARGS (the same deploy/launch.sh arguments as the learner's), PS_WAIT_S
# (seconds to wait for the learner's locator, default 600).
#
# This host's secrets (made for it by the learner job) are moved off the shared disk into a
# private directory on this node's local disk as the task starts, and removed when it ends.
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-$(dirname "${BASH_SOURCE[0]}")/../..}"
: "${PS_SHARED:?set PS_SHARED to a directory every node of the job sees}"
: "${PS_LEARNER_JOB:?set PS_LEARNER_JOB to the id of the learner job (deploy/slurm/submit.sh does)}"
file="$PS_SHARED/learner-$PS_LEARNER_JOB.locator"
deadline=$(( $(date +%s) + ${PS_WAIT_S:-600} ))
until [ -s "$file" ]; do
  [ "$(date +%s)" -lt "$deadline" ] || { echo "actor-hosts.sbatch: no $file after ${PS_WAIT_S:-600} s: is the learner job running?" >&2; exit 1; }
  sleep 2
done
read -r locator namespace secrets learner_job < "$file"
task=${SLURM_ARRAY_TASK_ID:-0}
job=${SLURM_ARRAY_JOB_ID:-${SLURM_JOB_ID:-local}}
name="actor-$learner_job-$task" # the name the learner job made this host's certificate and password for
[ -s "$secrets/$name/$name.password" ] || { echo "actor-hosts.sbatch: no $secrets/$name/$name.password: the learner job made secrets for fewer hosts (PS_HOSTS), or another task took them" >&2; exit 1; }
umask 077
mine=$(mktemp -d "${TMPDIR:-/tmp}/pointseek-secrets-$name.XXXXXX")
cp "$secrets/$name"/* "$mine/" && rm -rf "${secrets:?}/$name"
child=""
cleanup() {
  set +e
  rm -rf "$mine"
  if [ -n "$child" ]; then kill -TERM "$child" 2>/dev/null; wait "$child" 2>/dev/null; fi
}
trap cleanup EXIT
trap 'exit 143' TERM INT
set -f # PS_ARGS is split into words, never globbed
# shellcheck disable=SC2086 # PS_ARGS is a list of arguments
deploy/launch.sh --role actor-host --connect "$locator" --host "$name" \
  --actors "${PS_ACTORS:-8}" --run-dir "$PS_SHARED/actors-$job-$task" \
  --set "transport.namespace=$namespace" --set "transport.tls_ca=$mine/ca.pem" \
  --set "transport.tls_cert=$mine/{host}.pem" --set "transport.tls_key=$mine/{host}.key" \
  --set "transport.password_file=$mine/{host}.password" ${PS_ARGS:-} &
child=$!
wait "$child"
