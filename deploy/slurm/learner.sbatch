#!/usr/bin/env bash
#SBATCH --job-name=pointseek-learner
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --output=pointseek-learner-%j.out
# The learner host of a multi-host pointseek run: replay server, learner, its own actors and the
# bridge that remote actor hosts connect to (README, "Several hosts"). Submit it with
# deploy/slurm/submit.sh, which also submits the actor hosts as an array job that finds it.
#
# Environment (exported to the job):
#   PS_SHARED   a directory every node sees (required): the locator file and the run directories
#   PS_PORT     Zenoh TLS port to listen on (default 7447)
#   PS_HOSTS    the number of actor hosts (array tasks) the run will have (default 1): each gets a
#               certificate and a password
#   PS_ADDR     the address actor hosts reach this node at (default: its first `hostname -I` address)
#   PS_ACTORS   actors on this host (default 2)
#   PS_ARGS     further deploy/launch.sh arguments, the same for every host (e.g. "--preset paper
#               --duration 86400"; --set flags included)
#
# Secrets: the CA and every certificate and password are made on this node, in a private
# directory on its local disk (TMPDIR, else /tmp); the CA key is deleted as soon as the
# certificates are made and never reaches the shared disk, nor do the learner's own key and the
# users file. Each actor host's own files (CA certificate, its certificate, key and password) go
# to a directory of their own under PS_SHARED/secrets-<job>/ (0700), which that host's task moves
# off the shared disk when it starts (actor-hosts.sbatch); whatever is left is removed when this
# job ends. The locator file is per run: PS_SHARED/learner-<job>.locator.
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-$(dirname "${BASH_SOURCE[0]}")/../..}"
: "${PS_SHARED:?set PS_SHARED to a directory every node of the job sees}"
port=${PS_PORT:-7447}
addr=${PS_ADDR:-$(hostname -I | awk '{print $1}')}
[ -n "$addr" ] || { echo "learner.sbatch: no address found; set PS_ADDR" >&2; exit 2; }
job=${SLURM_JOB_ID:-local}
locator="tls/$addr:$port"
namespace="pointseek-$job"
mkdir -p "$PS_SHARED"
cargo build --release --locked --workspace --bins
umask 077
local_dir=$(mktemp -d "${TMPDIR:-/tmp}/pointseek-secrets-$job.XXXXXX")
shared_dir="$PS_SHARED/secrets-$job"
locator_file="$PS_SHARED/learner-$job.locator"
child=""
cleanup() {
  set +e
  rm -rf "$local_dir" "$shared_dir" "$locator_file"
  if [ -n "$child" ]; then kill -TERM "$child" 2>/dev/null; wait "$child" 2>/dev/null; fi
}
trap cleanup EXIT
trap 'exit 143' TERM INT
names=()
for i in $(seq 0 $(( ${PS_HOSTS:-1} - 1 ))); do names+=(--actor "actor-$job-$i"); done
target/release/bridge make-secrets --dir "$local_dir/s" --learner "learner-$job" --learner-name "$addr" "${names[@]}" >/dev/null
rm -f "$local_dir/s/ca.key"
mkdir -p "$shared_dir"
for i in $(seq 0 $(( ${PS_HOSTS:-1} - 1 ))); do
  h="actor-$job-$i"
  mkdir "$shared_dir/$h"
  cp "$local_dir/s/ca.pem" "$local_dir/s/$h.pem" "$local_dir/s/$h.key" "$local_dir/s/$h.password" "$shared_dir/$h/"
  rm -f "$local_dir/s/$h.key" "$local_dir/s/$h.password"
done
# The actor hosts read the locator, the run's Zenoh namespace, their secrets' directory and this
# job's id (their names are actor-<job>-<task>) from here (written atomically).
tmp="$locator_file.$$"
printf '%s %s %s %s\n' "$locator" "$namespace" "$shared_dir" "$job" > "$tmp" && mv "$tmp" "$locator_file"
set -f # PS_ARGS is split into words, never globbed
# shellcheck disable=SC2086 # PS_ARGS is a list of arguments
deploy/launch.sh --role learner-host --listen "$locator" --host "learner-$job" \
  --actors "${PS_ACTORS:-2}" --run-dir "$PS_SHARED/learner-$job" \
  --set "transport.namespace=$namespace" --set "transport.tls_ca=$local_dir/s/ca.pem" \
  --set "transport.tls_cert=$local_dir/s/{host}.pem" --set "transport.tls_key=$local_dir/s/{host}.key" \
  --set "transport.dictionary_file=$local_dir/s/users.txt" ${PS_ARGS:-} &
child=$!
wait "$child"
