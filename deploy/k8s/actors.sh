#!/usr/bin/env bash
# Prints the actor hosts 0…K-1 of a Kubernetes run: deploy/k8s/actors.yaml (host 0) once per
# host with its index, so that host i is the one-replica StatefulSet `pointseek-actor-<i>` whose
# pod `pointseek-actor-<i>-0` mounts only the Secret `pointseek-actor-<i>` (deploy/k8s/secrets.sh
# --actors K makes those). Apply the output instead of actors.yaml:
#
#   deploy/k8s/actors.sh --actors K | kubectl apply -f -
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
actors=""
while [ $# -gt 0 ]; do
  case "$1" in
    --actors) actors=$2; shift 2 ;;
    *) echo "actors.sh: unknown argument '$1' (see the header of this file)" >&2; exit 2 ;;
  esac
done
[[ "$actors" =~ ^[1-9][0-9]*$ ]] || { echo "actors.sh: --actors K (a positive integer) is required" >&2; exit 2; }
for i in $(seq 0 $((actors - 1))); do
  [ "$i" -gt 0 ] && echo "---"
  sed -e '/^#/d' -e "s/pointseek-actor-0\b/pointseek-actor-$i/g" actors.yaml
done
