#!/usr/bin/env bash
# Installs what is missing, builds, and runs the main job on the embedded default.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$SSP_ROOT"
cargo build --release --locked -p ssp-cli --bin ssp
SSP="$CARGO_TARGET_DIR/release/ssp"
"$SSP" demo "$@"
