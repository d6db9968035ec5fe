#!/usr/bin/env bash
# pointseek's main entry point: trains the paper's agent with a replay server, a learner and N actors.
#
#   deploy/launch.sh --actors N [--preset cpu|paper] [--config FILE] [--set key=value]...
#                    [--run-dir DIR] [--resume DIR] [--duration SECONDS] [--max-episodes E] [--cuda]
#
# It installs libtorch when needed (deploy/bootstrap.sh), builds the release binaries when they are
# missing or stale, validates the config, then starts the processes.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

actors=""; preset=cpu; config=""; sets=(); run_dir=""; resume=""; duration=""; max_episodes=""; flavour=()
usage() { sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; }
need() { [ $# -ge 2 ] && [ -n "$2" ] || { echo "launch.sh: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
  case "$1" in
    --actors) need "$@"; actors=$2; shift 2 ;;
    --preset) need "$@"; preset=$2; shift 2 ;;
    --config) need "$@"; config=$2; shift 2 ;;
    --set) need "$@"; sets+=(--set "$2"); shift 2 ;;
    --run-dir) need "$@"; run_dir=$2; shift 2 ;;
    --resume) need "$@"; resume=$2; shift 2 ;;
    --duration) need "$@"; duration=$2; shift 2 ;;
    --max-episodes) need "$@"; max_episodes=$2; shift 2 ;;
    --cuda) flavour=(--cuda); shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "launch.sh: unknown argument '$1'" >&2; usage >&2; exit 2 ;;
  esac
done
case "$preset" in cpu|paper) ;; *) echo "launch.sh: --preset must be cpu or paper, not '$preset'" >&2; exit 2 ;; esac
if [ -n "$actors" ] && ! [[ "$actors" =~ ^[1-9][0-9]*$ ]]; then echo "launch.sh: --actors must be a positive integer, not '$actors'" >&2; exit 2; fi
if [ -n "$duration" ] && ! [[ "$duration" =~ ^[0-9]+$ ]]; then echo "launch.sh: --duration takes whole seconds, not '$duration'" >&2; exit 2; fi
if [ -n "$max_episodes" ] && ! [[ "$max_episodes" =~ ^[0-9]+$ ]]; then echo "launch.sh: --max-episodes must be an integer, not '$max_episodes'" >&2; exit 2; fi
if [ -n "$config" ] && [ ! -f "$config" ]; then echo "launch.sh: config file '$config' does not exist" >&2; exit 2; fi
if [ -n "$resume" ] && [ ! -d "$resume" ]; then echo "launch.sh: run directory '$resume' does not exist" >&2; exit 2; fi

deploy/bootstrap.sh "${flavour[@]}"
command -v cargo >/dev/null 2>&1 || { echo "launch.sh: cargo is not installed (https://rustup.rs)" >&2; exit 1; }
echo "launch.sh: building release binaries (first time: several minutes)" >&2
cargo build --release --locked --workspace --bins

args=()
if [ -n "$resume" ]; then
  if [ -n "$config" ] || [ ${#sets[@]} -gt 0 ] || [ "$preset" != cpu ]; then
    echo "launch.sh: --resume uses the run directory's config.toml; drop --preset/--config/--set" >&2; exit 2
  fi
  args+=(--resume "$resume")
else
  args+=(--preset "$preset")
  [ -n "$config" ] && args+=(--config "$config")
  args+=("${sets[@]}")
  [ -n "$run_dir" ] && args+=(--run-dir "$run_dir")
fi
[ -n "$actors" ] && args+=(--actors "$actors")
[ -n "$duration" ] && args+=(--duration "$duration")
[ -n "$max_episodes" ] && args+=(--max-episodes "$max_episodes")
exec target/release/supervise "${args[@]}"
