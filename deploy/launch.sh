#!/usr/bin/env bash
# pointseek's main entry point: trains the paper's agent with a replay server, a learner and N actors.
#
#   deploy/launch.sh --actors N [--preset cpu|paper] [--config FILE] [--set key=value]...
#                    [--run-dir DIR] [--resume DIR] [--max-updates N] [--duration SECONDS]
#                    [--max-episodes E] [--cuda]
#                    [--role single|learner-host|actor-host] [--listen LOCATOR] [--connect LOCATOR]
#                    [--host NAME]
#   POINTSEEK_BIN_DIR=DIR: run the binaries in DIR and build nothing (default: build target/release)
#
# Several hosts (Zenoh between hosts, iceoryx2 on each): the learner host runs
#   deploy/launch.sh --role learner-host --listen tcp/<its address>:7447 --actors N ...
# and every actor host, with the same config flags and a run directory of its own,
#   deploy/launch.sh --role actor-host --connect tcp/<learner host>:7447 --actors N ...
#
# It installs libtorch when needed (deploy/bootstrap.sh), builds the release binaries when they are
# missing or stale (unless POINTSEEK_BIN_DIR names prebuilt ones: a packaged install, the README's
# test), validates the config, then starts the processes.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

role=single; listen=""; connect=""; host=""; actors=""; preset=cpu; config=""; sets=(); run_dir=""; resume=""; duration=""; max_episodes=""; max_updates=""; flavour=()
usage() { sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; }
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
    --max-updates) need "$@"; max_updates=$2; shift 2 ;;
    --cuda) flavour=(--cuda); shift ;;
    --role) need "$@"; role=$2; shift 2 ;;
    --listen) need "$@"; listen=$2; shift 2 ;;
    --connect) need "$@"; connect=$2; shift 2 ;;
    --host) need "$@"; host=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "launch.sh: unknown argument '$1'" >&2; usage >&2; exit 2 ;;
  esac
done
case "$preset" in cpu|paper) ;; *) echo "launch.sh: --preset must be cpu or paper, not '$preset'" >&2; exit 2 ;; esac
if [ -n "$resume" ] && { [ "$role" != single ] || [ -n "$host" ]; }; then
  echo "launch.sh: --resume keeps the host's role from the run directory's config.toml; drop --role/--listen/--connect/--host" >&2; exit 2
fi
case "$role" in
  single) { [ -z "$listen" ] && [ -z "$connect" ]; } || { echo "launch.sh: --listen/--connect need --role learner-host or actor-host" >&2; exit 2; } ;;
  learner-host) [ -n "$listen" ] && [ -z "$connect" ] || { echo "launch.sh: --role learner-host needs --listen LOCATOR (e.g. tcp/10.0.0.1:7447) and no --connect" >&2; exit 2; }
    sets+=(--set transport.kind=zenoh --set "transport.listen=[\"$listen\"]") ;;
  actor-host) [ -n "$connect" ] && [ -z "$listen" ] || { echo "launch.sh: --role actor-host needs --connect LOCATOR (the learner host's --listen) and no --listen" >&2; exit 2; }
    sets+=(--set transport.kind=zenoh --set "transport.connect=[\"$connect\"]") ;;
  *) echo "launch.sh: --role must be single, learner-host or actor-host, not '$role'" >&2; exit 2 ;;
esac
[ -n "$host" ] && sets+=(--set "transport.host=$host")
if [ -n "$actors" ] && ! [[ "$actors" =~ ^[1-9][0-9]*$ ]]; then echo "launch.sh: --actors must be a positive integer, not '$actors'" >&2; exit 2; fi
if [ -n "$duration" ] && ! [[ "$duration" =~ ^[0-9]+$ ]]; then echo "launch.sh: --duration takes whole seconds, not '$duration'" >&2; exit 2; fi
if [ -n "$max_episodes" ] && ! [[ "$max_episodes" =~ ^[0-9]+$ ]]; then echo "launch.sh: --max-episodes must be an integer, not '$max_episodes'" >&2; exit 2; fi
if [ -n "$max_updates" ] && ! [[ "$max_updates" =~ ^[1-9][0-9]*$ ]]; then echo "launch.sh: --max-updates must be a positive integer, not '$max_updates'" >&2; exit 2; fi
if [ -n "$config" ] && [ ! -f "$config" ]; then echo "launch.sh: config file '$config' does not exist" >&2; exit 2; fi
if [ -n "$resume" ] && [ ! -d "$resume" ]; then echo "launch.sh: run directory '$resume' does not exist" >&2; exit 2; fi

deploy/bootstrap.sh "${flavour[@]}"
bins=${POINTSEEK_BIN_DIR:-}
if [ -n "$bins" ]; then
  [ -x "$bins/supervise" ] || { echo "launch.sh: POINTSEEK_BIN_DIR='$bins' holds no supervise binary" >&2; exit 2; }
else
  command -v cargo >/dev/null 2>&1 || { echo "launch.sh: cargo is not installed (https://rustup.rs)" >&2; exit 1; }
  echo "launch.sh: building release binaries (first time: several minutes)" >&2
  cargo build --release --locked --workspace --bins
  bins=target/release
fi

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
[ -n "$max_updates" ] && args+=(--max-updates "$max_updates")
exec "$bins/supervise" "${args[@]}"
