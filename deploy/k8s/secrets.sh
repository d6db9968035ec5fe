#!/usr/bin/env bash
# Makes the secrets of the Kubernetes multi-host run and prints them as two Secret manifests:
# `pointseek-learner-secrets` (the CA certificate, the learner's certificate and key, the users
# file of every actor host's password) and `pointseek-actor-secrets` (the CA certificate and each
# actor pod's certificate, key and password, by pod name: pointseek-actors-0 … -K-1). Nothing is
# written to the repository; the generated files go to a private temporary directory that is
# removed afterwards, unless --keep DIR keeps them (the CA key signs further hosts).
#
#   deploy/k8s/secrets.sh --actors K [--bridge PATH] [--keep DIR] > secrets.yaml
#   kubectl apply -f secrets.yaml        # then: kubectl apply -f deploy/k8s/
#
# K is the most actor pods the run will have (`kubectl scale statefulset/pointseek-actors` beyond
# it needs new secrets). PATH is the `bridge` binary (default: target/release/bridge, else
# target/debug/bridge).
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
for i in $(seq 0 $((actors - 1))); do args+=(--actor "pointseek-actors-$i"); done
"$bridge" "${args[@]}" >&2
b64() { base64 -w0 < "$1"; }
secret() { # name, then files
  local name=$1; shift
  printf 'apiVersion: v1\nkind: Secret\nmetadata:\n  name: %s\n  labels: {app.kubernetes.io/name: pointseek}\ntype: Opaque\ndata:\n' "$name"
  for f in "$@"; do printf '  %s: %s\n' "$(basename "$f")" "$(b64 "$f")"; done
}
secret pointseek-learner-secrets "$dir/s/ca.pem" "$dir/s/learner.pem" "$dir/s/learner.key" "$dir/s/users.txt"
echo "---"
files=("$dir/s/ca.pem")
for i in $(seq 0 $((actors - 1))); do
  h="$dir/s/pointseek-actors-$i"; files+=("$h.pem" "$h.key" "$h.password")
done
secret pointseek-actor-secrets "${files[@]}"
