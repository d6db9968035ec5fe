#!/usr/bin/env bash
# Makes the secrets of the Kubernetes multi-host run and prints them as Secret manifests:
# `pointseek-learner-secrets` (the CA certificate, the learner's certificate and key, the users
# file of every actor host's password) and one `pointseek-actor-<i>` per actor host i (the CA
# certificate and that host's own certificate, key and password, named by its pod,
# pointseek-actor-<i>-0): each actor pod mounts its own Secret only (deploy/k8s/actors.sh). The
# CA's key never goes into the cluster: the generated files go to a private temporary directory
# on this machine that is removed afterwards, unless --keep DIR keeps them here (the CA key
# signs further hosts). Nothing is written to the repository.
#
#   deploy/k8s/secrets.sh --actors K [--bridge PATH] [--keep DIR] > secrets.yaml
#   kubectl apply -f secrets.yaml        # then: kubectl apply -f deploy/k8s/ and
#   deploy/k8s/actors.sh --actors K | kubectl apply -f -
#
# K is the most actor hosts the run will have (more need new secrets). PATH is the `bridge`
# binary (default: target/release/bridge, else target/debug/bridge).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
actors=""; bridge=""; keep=""
while [ $# -gt 0 ]; do
  case "$1" in
    --actors) actors=$2; shift 2 ;;
    --bridge) bridge=$2; shift 2 ;;
    --keep) keep=$2; shift 2 ;;
    *) echo "secrets.sh: unknown argument '$1' (see the header of this file)" >&2; exit 2 ;;
  esac
done
[[ "$actors" =~ ^[1-9][0-9]*$ ]] || { echo "secrets.sh: --actors K (a positive integer) is required" >&2; exit 2; }
if [ -z "$bridge" ]; then
  for b in target/release/bridge target/debug/bridge; do [ -x "$b" ] && { bridge=$b; break; }; done
fi
[ -n "$bridge" ] && [ -x "$bridge" ] || { echo "secrets.sh: no bridge binary (cargo build --release --bins, or --bridge PATH)" >&2; exit 1; }
umask 077
if [ -n "$keep" ]; then dir=$keep; else dir=$(mktemp -d); trap 'rm -rf "$dir"' EXIT; fi
args=(make-secrets --dir "$dir/s" --learner learner --learner-name pointseek-learner)
for i in $(seq 0 $((actors - 1))); do args+=(--actor "pointseek-actor-$i-0"); done
"$bridge" "${args[@]}" >&2
b64() { base64 -w0 < "$1"; }
secret() { # name, then files
  local name=$1; shift
  printf 'apiVersion: v1\nkind: Secret\nmetadata:\n  name: %s\n  labels: {app.kubernetes.io/name: pointseek}\ntype: Opaque\ndata:\n' "$name"
  for f in "$@"; do printf '  %s: %s\n' "$(basename "$f")" "$(b64 "$f")"; done
}
secret pointseek-learner-secrets "$dir/s/ca.pem" "$dir/s/learner.pem" "$dir/s/learner.key" "$dir/s/users.txt"
for i in $(seq 0 $((actors - 1))); do
  h="$dir/s/pointseek-actor-$i-0"
  echo "---"
  secret "pointseek-actor-$i" "$dir/s/ca.pem" "$h.pem" "$h.key" "$h.password"
done
