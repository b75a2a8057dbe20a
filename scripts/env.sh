# Sourced by the project's scripts: runs the idempotent set-up, then loads the build environment.
# shellcheck shell=bash
SSP_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export SSP_ROOT
bash "$SSP_ROOT/scripts/setup.sh"
# shellcheck disable=SC1091
source "${SSP_HOME:-$HOME/.cache/ssp-slam}/env.sh"
# A build cache outside the clone: repeat runs (and CI on the same machine) reuse compiled
# dependencies; a cold machine simply fills it.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${SSP_HOME:-$HOME/.cache/ssp-slam}/target}"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
