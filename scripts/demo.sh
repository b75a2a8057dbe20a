#!/usr/bin/env bash
# Installs what is missing, builds with the Rerun recording (feature `rerun`; SSP_DEMO_RERUN=0
# builds without it), and runs the demo on the embedded default: `ssp demo` writes demo-out/
# (trajectory, stats.json, APE/RPE, trajectory.png, run.rrd) and prints a summary and how to
# open the recording.
# The first build of the Rerun SDK takes ~20 minutes on 2 cores (set-up, once); later ones reuse
# the cache. The viewer itself is optional: `bash scripts/setup-rerun.sh` installs
# rerun-sdk==0.36.3.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$SSP_ROOT"
if [ "${SSP_DEMO_RERUN:-1}" = "0" ]; then
    cargo build --release --locked -p ssp-cli --bin ssp
elif ! cargo build --release --locked -p ssp-cli --bin ssp --features rerun; then
    echo "[demo] the build with the Rerun feature failed (see above); building without it:" \
         "the demo then runs without demo-out/run.rrd" >&2
    cargo build --release --locked -p ssp-cli --bin ssp
fi
SSP="$CARGO_TARGET_DIR/release/ssp"
"$SSP" demo "$@"
