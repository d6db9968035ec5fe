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
#               certificate and a password, made here in PS_SHARED/secrets-<job> (0600 files)
#   PS_ADDR     the address actor hosts reach this node at (default: its first `hostname -I` address)
#   PS_ACTORS   actors on this host (default 2)
#   PS_ARGS     further deploy/launch.sh arguments, the same for every host (e.g. "--preset paper
#               --duration 86400"; --set flags included)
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
# Secure by default: mutual TLS with a certificate per host and a password per actor host
# (`bridge make-secrets`), in a directory only this user can read.
cargo build --release --locked --workspace --bins
secrets="$PS_SHARED/secrets-$job"
names=()
for i in $(seq 0 $(( ${PS_HOSTS:-1} - 1 ))); do names+=(--actor "actor-$job-$i"); done
(umask 077; target/release/bridge make-secrets --dir "$secrets" --learner "learner-$job" --learner-name "$addr" "${names[@]}" >/dev/null)
# The actor hosts read the locator, the run's Zenoh namespace, the secrets directory and this job's
# id (their names are actor-<job>-<task>) from here (written atomically).
tmp="$PS_SHARED/.learner.locator.$$"
printf '%s %s %s %s\n' "$locator" "$namespace" "$secrets" "$job" > "$tmp" && mv "$tmp" "$PS_SHARED/learner.locator"
trap 'rm -f "$PS_SHARED/learner.locator"' EXIT
set -f # PS_ARGS is split into words, never globbed
# shellcheck disable=SC2086 # PS_ARGS is a list of arguments
deploy/launch.sh --role learner-host --listen "$locator" --host "learner-$job" \
  --actors "${PS_ACTORS:-2}" --run-dir "$PS_SHARED/learner-$job" \
  --set "transport.namespace=$namespace" --set "transport.tls_ca=$secrets/ca.pem" \
  --set "transport.tls_cert=$secrets/{host}.pem" --set "transport.tls_key=$secrets/{host}.key" \
  --set "transport.dictionary_file=$secrets/users.txt" ${PS_ARGS:-}
