#!/usr/bin/env bash
# Offline checks of the cluster launchers: the Kubernetes manifests against the API schemas
# (kubernetes-validate --strict, installed from PyPI into the cache on first use; the schemas ship
# with it) and against the Pod Security "restricted" profile and the project's pod rules
# (deploy/k8s/check-pods.py), the actor hosts deploy/k8s/actors.sh prints, the Secrets
# deploy/k8s/secrets.sh makes with the built bridge binary (BRIDGE=PATH, else target/debug/bridge),
# and the Slurm scripts' syntax. Run by deploy/test.sh after the build.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cache=${POINTSEEK_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/pointseek}
# The venv is built in a temporary directory and renamed into place, so it is run through its
# python (`python -m`): the entry-point scripts pip writes name the temporary path in their shebang.
if command -v kubernetes-validate >/dev/null 2>&1; then
  kv=(kubernetes-validate)
else
  venv="$cache/venv-kubernetes-validate"
  if ! "$venv/bin/python" -c 'import kubernetes_validate' >/dev/null 2>&1; then
    echo "check-manifests: installing kubernetes-validate into $venv" >&2
    python3 -m venv "$venv.tmp.$$" && "$venv.tmp.$$/bin/pip" install --quiet kubernetes-validate \
      && rm -rf "$venv" && mv "$venv.tmp.$$" "$venv" \
      || { rm -rf "$venv.tmp.$$"; echo "check-manifests: could not install kubernetes-validate" >&2; exit 1; }
  fi
  kv=("$venv/bin/python" -m kubernetes_validate)
fi
# A Python with PyYAML for check-pods.py (kubernetes-validate's venv has it).
py=python3
[ -n "${venv:-}" ] && py="$venv/bin/python"
"${kv[@]}" --strict --quiet deploy/k8s/*.yaml
"$py" deploy/k8s/check-pods.py deploy/k8s/*.yaml
hosts=$(mktemp); deploy/k8s/actors.sh --actors 3 > "$hosts"
[ "$(grep -c '^kind: StatefulSet' "$hosts")" = 3 ] || { echo "check-manifests: actors.sh --actors 3 did not print 3 hosts" >&2; exit 1; }
"${kv[@]}" --strict --quiet "$hosts" && "$py" deploy/k8s/check-pods.py "$hosts"
rm -f "$hosts"
# The Secrets deploy/k8s/secrets.sh makes (with the bridge binary just built; never committed).
bridge=${BRIDGE:-}
[ -z "$bridge" ] && for b in target/debug/bridge target/release/bridge; do [ -x "$b" ] && { bridge=$b; break; }; done
if [ -n "$bridge" ]; then
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  deploy/k8s/secrets.sh --actors 2 --bridge "$bridge" > "$tmp/secrets.yaml" 2>/dev/null
  grep -q 'pointseek-actor-1-0.password' "$tmp/secrets.yaml" || { echo "check-manifests: secrets.sh made no actor secrets" >&2; exit 1; }
  "${kv[@]}" --strict --quiet "$tmp/secrets.yaml"
  "$py" deploy/k8s/check-pods.py "$tmp/secrets.yaml"
else
  echo "check-manifests: no bridge binary built: the generated Secrets were not checked" >&2
  exit 1
fi
for f in deploy/slurm/*.sbatch deploy/slurm/*.sh deploy/k8s/*.sh; do bash -n "$f"; done
echo "check-manifests: deploy/k8s and deploy/slurm are valid" >&2
