#!/usr/bin/env bash
# Runs pointseek's whole test suite on a fresh machine: installs libtorch into the shared cache when
# needed (deploy/bootstrap.sh), checks formatting, lints, API docs and dependencies, builds every
# binary the process tests start (one build, through clippy's driver), then runs all tests.
#
#   deploy/test.sh [extra cargo test arguments, e.g. -- sim::]
#
# Environment: POINTSEEK_CACHE (libtorch cache root), CARGO_TARGET_DIR (as cargo).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
start=$(date +%s)
# Each step's wall time and the CPU time of the processes it waited for, printed as it ends, so a
# slow run says where its time went (docs/performance.md tracks the fresh-clone budget).
tick=$(getconf CLK_TCK) step_start=$start step_cpu=0
step_done() {
  local now cpu
  now=$(date +%s)
  cpu=$(awk -v t="$tick" '{ print int(($16 + $17) / t) }' "/proc/$$/stat")
  echo "test.sh: $1 took $(( now - step_start )) s ($(( cpu - step_cpu )) s of CPU)"
  step_start=$now step_cpu=$cpu
}
command -v cargo >/dev/null 2>&1 || { echo "test.sh: cargo is not installed (https://rustup.rs)" >&2; exit 1; }
deploy/bootstrap.sh --cpu
step_done "libtorch (bootstrap)"
# The habits CI keeps: the tree is rustfmt-clean (rustfmt.toml); clippy finds nothing, tests
# included, and every public item is documented (`missing_docs`, every `unsafe` block has its
# SAFETY comment: [workspace.lints]); the API docs build without a warning; no dependency is
# declared and unused (cargo machete).
cargo fmt --all --check || { echo "test.sh: run 'cargo fmt --all'" >&2; exit 1; }
# One build serves the lints, the API docs and the tests: the workspace's own crates are compiled by
# deploy/check-crate.sh (clippy's driver: clippy's lints, warnings denied; then rustdoc on each
# library and binary from the metadata the build has just made, warnings denied), so the binaries
# and test binaries clippy checked are the ones the process tests start, and the dependencies are
# compiled once, not once for clippy, once for `cargo doc` (in check mode) and once for the tests.
# The same environment for `cargo test` below keeps that build fresh. (By hand, the same checks are
# `cargo clippy --workspace --all-targets -- -D warnings` and
# `RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps`.)
export POINTSEEK_CLIPPY_DRIVER="$(command -v clippy-driver)"
[ -x "$POINTSEEK_CLIPPY_DRIVER" ] || { echo "test.sh: clippy is not installed (rustup component add clippy)" >&2; exit 1; }
export RUSTC_WORKSPACE_WRAPPER="$PWD/deploy/check-crate.sh"
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
target=${CARGO_TARGET_DIR:-target}
# --timings: target/cargo-timings/ says which crates a slow build spent its time on.
cargo build --workspace --bins --tests --locked --timings
step_done "the build"
cache=${POINTSEEK_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/pointseek}
machete="$cache/tools/bin/cargo-machete"
if [ ! -x "$machete" ]; then
  echo "test.sh: installing cargo-machete 0.9.1 into $cache/tools"
  # A debug build: 43 s instead of 90 s to compile, 5 s to scan the workspace.
  cargo install --quiet --debug --locked --version 0.9.1 --root "$cache/tools" cargo-machete
fi
"$machete" || { echo "test.sh: cargo machete found unused dependencies" >&2; exit 1; }
deploy/check-manifests.sh
step_done "dependency and manifest checks"
# Tests that need root (network namespaces, tmpfs mounts) are #[ignore]d, so an ordinary user sees
# them reported as ignored, never as passed; as root they run with the rest.
include=()
[ "$(id -u)" = 0 ] && include=(--include-ignored)
if printf '%s\n' "$@" | grep -qx -- '--'; then
  cargo test --workspace --locked "$@" "${include[@]}"
else
  cargo test --workspace --locked "$@" -- "${include[@]}"
fi
step_done "the Rust tests"
# The Python package (python/): `pip install ./python` as a user runs it, into a fresh virtual
# environment, then its tests against the binaries built above. maturin builds the extension with
# the dev profile here, so it reuses this build's compiled dependencies (a user's install is a
# release build).
venv="$target/python-test-venv"
rm -rf "$venv"
python3 -m venv "$venv"
MATURIN_PEP517_ARGS="--profile dev" "$venv/bin/pip" install --quiet --disable-pip-version-check "./python[test]"
POINTSEEK_BIN_DIR="$target/debug" "$venv/bin/python" -m pytest -q -p no:cacheprovider python/tests
step_done "the Python package"
echo "test.sh: all tests passed in $(( $(date +%s) - start )) s"
