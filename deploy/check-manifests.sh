#!/usr/bin/env bash
# Offline checks of the cluster launchers: the Kubernetes manifests against the API schemas
# (kubernetes-validate --strict, installed from PyPI into the cache on first use; the schemas ship
# with it) and the Slurm scripts' syntax. Run by deploy/test.sh.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cache=${POINTSEEK_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/pointseek}
kv=$(command -v kubernetes-validate || true)
if [ -z "$kv" ]; then
  venv="$cache/venv-kubernetes-validate"
  if [ ! -x "$venv/bin/kubernetes-validate" ]; then
    echo "check-manifests: installing kubernetes-validate into $venv" >&2
    python3 -m venv "$venv.tmp.$$" && "$venv.tmp.$$/bin/pip" install --quiet kubernetes-validate \
      && rm -rf "$venv" && mv "$venv.tmp.$$" "$venv" \
      || { rm -rf "$venv.tmp.$$"; echo "check-manifests: could not install kubernetes-validate" >&2; exit 1; }
  fi
  kv="$venv/bin/kubernetes-validate"
fi
"$kv" --strict --quiet deploy/k8s/*.yaml
for f in deploy/slurm/*.sbatch deploy/slurm/*.sh; do bash -n "$f"; done
echo "check-manifests: deploy/k8s and deploy/slurm are valid" >&2
