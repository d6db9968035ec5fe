#!/usr/bin/env bash
# Runs pointseek's whole test suite on a fresh machine: installs libtorch into the shared cache when
# needed (deploy/bootstrap.sh), checks formatting and clippy, builds every binary the process tests
# start, then runs all tests.
#
#   deploy/test.sh [extra cargo test arguments, e.g. -- sim::]
#
# Environment: POINTSEEK_CACHE (libtorch cache root), CARGO_TARGET_DIR (as cargo).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
start=$(date +%s)
command -v cargo >/dev/null 2>&1 || { echo "test.sh: cargo is not installed (https://rustup.rs)" >&2; exit 1; }
deploy/bootstrap.sh --cpu
# The habits CI keeps: the tree is rustfmt-clean (rustfmt.toml) and clippy finds nothing, tests
# included (clippy needs the libtorch that bootstrap.sh points .libtorch at).
cargo fmt --all --check || { echo "test.sh: run 'cargo fmt --all'" >&2; exit 1; }
cargo clippy --workspace --all-targets --locked -- -D warnings
# The process tests start the real binaries; build them (same profile as the tests) first.
cargo build --workspace --bins --locked
deploy/check-manifests.sh
cargo test --workspace --locked "$@"
echo "test.sh: all tests passed in $(( $(date +%s) - start )) s"
