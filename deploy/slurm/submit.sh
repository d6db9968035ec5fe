#!/usr/bin/env bash
# Submits a multi-host pointseek run to Slurm: one learner-host job, then K actor hosts as an array
# job that starts after it (each task finds the learner through PS_SHARED/learner-<job>.locator).
#
#   PS_SHARED=/shared/pointseek deploy/slurm/submit.sh --hosts K [--actors-per-host N]
#       [--learner-actors M] [-- launch.sh arguments for every host, e.g. --preset paper]
#
# Any further sbatch options (partition, time, account) go in SBATCH_* environment variables,
# e.g. SBATCH_PARTITION=cpu SBATCH_TIMELIMIT=24:00:00. Prints the two job ids.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
hosts=1; per_host=8; learner_actors=2
while [ $# -gt 0 ]; do
  case "$1" in
    --hosts) hosts=$2; shift 2 ;;
    --actors-per-host) per_host=$2; shift 2 ;;
    --learner-actors) learner_actors=$2; shift 2 ;;
    --) shift; break ;;
    *) echo "submit.sh: unknown argument '$1' (see the header of this file)" >&2; exit 2 ;;
  esac
done
[[ "$hosts" =~ ^[1-9][0-9]*$ ]] || { echo "submit.sh: --hosts must be a positive integer" >&2; exit 2; }
: "${PS_SHARED:?set PS_SHARED to a directory every node sees}"
command -v sbatch >/dev/null || { echo "submit.sh: sbatch not found (is this a Slurm login node?)" >&2; exit 1; }
export PS_SHARED PS_ARGS="$*"
learner=$(PS_ACTORS=$learner_actors PS_HOSTS=$hosts sbatch --parsable --export=ALL --output="$PS_SHARED/pointseek-learner-%j.out" \
  deploy/slurm/learner.sbatch)
actors=$(PS_ACTORS=$per_host PS_LEARNER_JOB=$learner sbatch --parsable --export=ALL --array=0-$((hosts - 1)) \
  --output="$PS_SHARED/pointseek-actors-%A-%a.out" \
  --dependency="after:$learner" deploy/slurm/actor-hosts.sbatch)
echo "learner job $learner, actor-host array job $actors ($hosts hosts × $per_host actors)"
