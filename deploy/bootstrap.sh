#!/usr/bin/env bash
# Installs libtorch (PyTorch 2.15.0, the version tch 0.27 / torch-sys pins) into a cache directory
# outside the repository, shared by every clone, and prints the environment to build against it.
# It also makes sure the HDF5 C library is there (the learner's ModelNet40 / ShapeNet Parts
# loaders link it): when no HDF5 is found, Debian's libhdf5-dev is installed with apt-get (as
# root, idempotent: nothing is done once it is installed).
#
#   deploy/bootstrap.sh [--cuda|--cpu] [--print-env] [--quiet]
#
# It also points the repository's `.libtorch` link (git-ignored) at the install, which
# `.cargo/config.toml` hands to torch-sys as LIBTORCH, so a plain `cargo build` works afterwards.
# When the link changes (e.g. cpu -> cuda), torch-sys is cleaned so that it relinks.
#
# Environment:
#   POINTSEEK_CACHE   cache root (default: ${XDG_CACHE_HOME:-$HOME/.cache}/pointseek)
#   POINTSEEK_TORCH   explicit libtorch directory to use instead (must contain lib/libtorch_cpu.so)
#   HDF5_DIR          an HDF5 (1.10 or newer) install to build against instead of the system one
#
# The CPU flavour (default unless an NVIDIA GPU is visible) installs the torch wheel with --no-deps
# plus the two CUDA runtime wheels libtorch_cpu.so links against (about 550 MB download). The CUDA
# flavour installs the full wheel with its dependencies (about 3 GB). Each install goes to a staging
# directory that is renamed into place only after it has been verified, so an interrupted download
# is never used: the next run finds no finished install and starts again. Every wheel is checked
# against the SHA-256 digests pinned in deploy/torch-wheels.sha256 before it is unpacked.
set -euo pipefail

TORCH_VERSION=2.15.0
CUDA_RT=13.2.86
flavour=""
print_env=0
quiet=0
for arg in "$@"; do
  case "$arg" in
    --cuda) flavour=cuda ;;
    --cpu) flavour=cpu ;;
    --print-env) print_env=1 ;;
    --quiet) quiet=1 ;;
    -h|--help) sed -n '2,22p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "bootstrap.sh: unknown argument '$arg' (see --help)" >&2; exit 2 ;;
  esac
done
log() { [ "$quiet" = 1 ] || echo "bootstrap: $*" >&2; }
die() { echo "bootstrap: error: $*" >&2; exit 1; }

if [ -z "$flavour" ]; then
  if [ -n "${POINTSEEK_FLAVOUR:-}" ]; then flavour=$POINTSEEK_FLAVOUR
  elif command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then flavour=cuda
  else flavour=cpu; fi
fi
case "$flavour" in cpu|cuda) ;; *) die "POINTSEEK_FLAVOUR must be cpu or cuda, not '$flavour'";; esac

# HDF5: the hdf5-metno crate links the system library (found by pkg-config, or HDF5_DIR).
ensure_hdf5() {
  if [ -n "${HDF5_DIR:-}" ]; then
    [ -d "$HDF5_DIR/include" ] || die "HDF5_DIR=$HDF5_DIR has no include/ directory"
    return 0
  fi
  if command -v pkg-config >/dev/null 2>&1 && pkg-config --exists hdf5 2>/dev/null; then return 0; fi
  [ -f /usr/include/hdf5/serial/hdf5.h ] && return 0
  command -v apt-get >/dev/null 2>&1 || die "the HDF5 library is missing: install it (e.g. libhdf5-dev) or set HDF5_DIR"
  [ "$(id -u)" = 0 ] || die "the HDF5 library is missing: run 'apt-get install libhdf5-dev pkg-config' as root (or set HDF5_DIR)"
  log "installing libhdf5-dev (HDF5 for the supervised datasets' loaders)"
  local pkgs=(libhdf5-dev pkg-config)
  if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${pkgs[@]}" >&2; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >&2 || die "apt-get update failed"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${pkgs[@]}" >&2 || die "apt-get could not install ${pkgs[*]}"
  fi
}
ensure_hdf5

cache=${POINTSEEK_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/pointseek}
dest="$cache/torch-$TORCH_VERSION-$flavour"

# verify DIR: a complete, loadable libtorch of the pinned version
verify() {
  local t="$1/torch"
  [ -f "$t/lib/libtorch_cpu.so" ] || { echo "missing $t/lib/libtorch_cpu.so"; return 1; }
  [ -f "$t/include/torch/csrc/api/include/torch/torch.h" ] || { echo "missing C++ headers"; return 1; }
  local v
  v=$(cat "$t/version.py" 2>/dev/null | sed -n "s/^__version__ = '\(.*\)'/\1/p")
  case "$v" in "$TORCH_VERSION"|"$TORCH_VERSION"+*) ;; *) echo "version is '$v', need $TORCH_VERSION"; return 1;; esac
  if command -v ldd >/dev/null 2>&1; then
    local missing
    missing=$(ldd "$t/lib/libtorch_cpu.so" 2>/dev/null | grep 'not found' || true)
    [ -z "$missing" ] || { echo "unresolved libraries: $missing"; return 1; }
  fi
  if [ "$1" != "${POINTSEEK_TORCH:-}" ] && [ ! -f "$1/.complete" ]; then echo "no .complete marker"; return 1; fi
  return 0
}

# check_digests DIR: every wheel in DIR is named in torch-wheels.sha256 with the digest it has
digests="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/torch-wheels.sha256"
check_digests() {
  local f name want have n=0 bad=""
  [ -f "$digests" ] || { echo "the digest list $digests is missing"; return 1; }
  for f in "$1"/*; do
    [ -f "$f" ] || continue
    name=$(basename "$f")
    n=$((n + 1))
    want=$(awk -v n="$name" '$1 !~ /^#/ && $2 == n { print $1 }' "$digests")
    if [ -z "$want" ]; then bad="$bad"$'\n'"  refusing $name: no digest for it in $digests"; continue; fi
    have=$(sha256sum "$f" | cut -d' ' -f1)
    [ "$have" = "$want" ] || bad="$bad"$'\n'"  refusing $name: its sha256 is $have, $digests pins $want"
  done
  [ "$n" -gt 0 ] || { echo "pip downloaded no wheel"; return 1; }
  [ -z "$bad" ] || { echo "wheels that do not match the pinned digests (nothing was installed):$bad"; return 1; }
  log "sha256 of $n wheel(s) matches $digests"
}

emit_env() {
  local t="$1/torch"
  echo "export LIBTORCH='$t'"
  echo "export POINTSEEK_LIBTORCH_FLAVOUR='$flavour'"
}

link_repo() {
  local target="$1/torch" repo
  repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
  local link="$repo/.libtorch"
  local old=""
  [ -L "$link" ] && old=$(readlink "$link")
  if [ "$old" != "$target" ]; then
    ln -sfn "$target" "$link"
    if [ -n "$old" ] && [ -d "$repo/target" ] && command -v cargo >/dev/null 2>&1; then
      log "libtorch changed ($old -> $target): cleaning torch-sys so it relinks"
      (cd "$repo" && cargo clean -p torch-sys >/dev/null 2>&1) || true
    fi
  fi
}

if [ -n "${POINTSEEK_TORCH:-}" ]; then
  root=$(dirname "$POINTSEEK_TORCH")
  if ! why=$(verify "$root"); then die "POINTSEEK_TORCH=$POINTSEEK_TORCH is not usable: $why"; fi
  link_repo "$root"
  [ "$print_env" = 1 ] && emit_env "$root"
  exit 0
fi

if why=$(verify "$dest"); then
  log "libtorch $TORCH_VERSION ($flavour) ready in $dest"
else
  if [ -d "$dest" ]; then log "existing install in $dest is unusable ($why): reinstalling"; rm -rf "$dest"; fi
  command -v python3 >/dev/null 2>&1 || die "python3 with pip is needed to fetch the torch wheel"
  mkdir -p "$cache"
  # One installer at a time per cache (two clones bootstrapping together).
  exec 9>"$cache/.lock"
  if command -v flock >/dev/null 2>&1; then flock 9; fi
  if why=$(verify "$dest"); then
    log "another bootstrap finished the install meanwhile"
  else
    stage="$cache/.staging-$flavour-$$"
    rm -rf "$cache"/.staging-"$flavour"-* 2>/dev/null || true
    mkdir -p "$stage"
    log "installing PyTorch $TORCH_VERSION ($flavour) into $dest (one time; ~550 MB for cpu, ~3 GB for cuda)"
    if [ "$flavour" = cpu ]; then
      pkgs=(torch=="$TORCH_VERSION" nvidia-cuda-runtime=="$CUDA_RT" nvidia-cuda-cupti=="$CUDA_RT")
      deps=(--no-deps)
    else
      pkgs=(torch=="$TORCH_VERSION")
      deps=()
    fi
    # Download first, check every wheel against the pinned digests, and only then install from
    # the checked files (so a wheel swapped on the index or in a mirror is never unpacked).
    wheels="$cache/.wheels-$flavour-$$"
    rm -rf "$cache"/.wheels-"$flavour"-* 2>/dev/null || true
    mkdir -p "$wheels"
    if ! python3 -m pip download --disable-pip-version-check --no-input --no-deps --only-binary=:all: -d "$wheels" "${pkgs[@]}" >&2; then
      rm -rf "$stage" "$wheels"
      die "pip could not download ${pkgs[*]} (is the package index reachable?)"
    fi
    if ! why=$(check_digests "$wheels"); then
      rm -rf "$stage" "$wheels"
      die "$why"
    fi
    if [ "$flavour" = cpu ]; then
      installed=(python3 -m pip install --disable-pip-version-check --no-input --no-compile --no-index --no-deps --target "$stage" "$wheels"/*.whl)
    else
      # The CUDA wheel's own dependencies (the nvidia-* runtime wheels) come from the index at
      # the exact versions torch's metadata pins; only the torch wheel itself is digest-checked.
      installed=(python3 -m pip install --disable-pip-version-check --no-input --no-compile --target "$stage" "$wheels"/*.whl)
    fi
    if ! "${installed[@]}" >&2; then
      rm -rf "$stage" "$wheels"
      die "pip could not install the checked wheels of ${pkgs[*]}"
    fi
    rm -rf "$wheels"
    if ! why=$(verify_stage() { touch "$stage/.complete"; verify "$stage"; }; verify_stage); then
      rm -rf "$stage"
      die "the installed libtorch failed verification: $why"
    fi
    mv "$stage" "$dest"
    log "libtorch $TORCH_VERSION ($flavour) installed in $dest"
  fi
fi
link_repo "$dest"
[ "$print_env" = 1 ] && emit_env "$dest"
exit 0
