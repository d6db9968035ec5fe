#!/usr/bin/env bash
# check-crate.sh: the RUSTC_WORKSPACE_WRAPPER of deploy/test.sh. Cargo runs it as
# `check-crate.sh <rustc> <args…>` for each of the workspace's own crates (never a dependency).
# It compiles the crate with clippy's driver (clippy's lints; CLIPPY_ARGS from test.sh denies
# warnings), then, for a library or a binary (not a test harness, not a build script), builds its API
# docs with rustdoc from the dependency metadata the build has just made, warnings denied — what
# `cargo doc --workspace --no-deps` checks, without `cargo doc`'s second pass over every dependency
# in check mode (~450 crates, 5-6 CPU-minutes on a fresh target). The docs go to
# <target>/debug/crate-docs/<crate>-<metadata>/ (one directory per crate: rustdoc's shared files
# are not written by two crates at once).
set -uo pipefail
rustc=$1
shift
clippy=${POINTSEEK_CLIPPY_DRIVER:-$(command -v clippy-driver)}
"$clippy" "$rustc" "$@" || exit
# A compile of a crate, not one of cargo's probes (`-vV`, `--print …`).
doc=() name="" type="" out="" meta="" harness=0 externs=" "
while [ $# -gt 0 ]; do
  case $1 in
    --test) harness=1 ;;
    --crate-name) name=$2; doc+=("$1" "$2"); shift ;;
    --crate-type) type=$2; doc+=("$1" "$2"); shift ;;
    --extern) externs+="${2%%=*} "; doc+=("$1" "$2"); shift ;;
    --cfg | --check-cfg | -L | -W | -D | -A | -F | --cap-lints) doc+=("$1" "$2"); shift ;;
    --edition=* | --warn=* | --deny=* | --allow=* | --forbid=*) doc+=("$1") ;;
    --out-dir) out=$2; shift ;;
    -C) [[ $2 == metadata=* ]] && meta=${2#metadata=}; shift ;;
    --error-format=* | --json=* | --emit=* | -C* | --diagnostic-width=*) ;;
    --error-format | --json | --emit | --diagnostic-width) shift ;;
    -*) ;;
    *.rs) doc+=("$1") ;;
  esac
  shift
done
[ -n "$name" ] && [ -n "$out" ] && [ "$harness" = 0 ] || exit 0
case $name in build_script_*) exit 0 ;; esac
case $type in
  lib | rlib | cdylib | proc-macro) ;;
  # As `cargo doc` documents a binary: with its private items, and not at all where the package's
  # library has the same name (the binary links it as an extern of that name).
  bin) [[ $externs == *" $name "* ]] && exit 0; doc+=(--document-private-items) ;;
  *) exit 0 ;;
esac
dest="$(dirname "$out")/crate-docs/$name-$meta"
rustdoc=${rustc%rustc}rustdoc
[ -x "$rustdoc" ] || rustdoc=rustdoc
"$rustdoc" "${doc[@]}" -o "$dest" -D warnings || {
  echo "check-crate.sh: the API docs of crate $name do not build without warnings (rustdoc, above)" >&2
  exit 1
}
