#!/usr/bin/env bash
# Installs what is missing, builds, and runs the whole test suite:
#   cargo fmt --check, cargo clippy --all-targets -D warnings, cargo test (workspace).
# Long tests are `#[ignore]`d; run them with `scripts/test.sh --ignored`.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$SSP_ROOT"
start=$(date +%s)
echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy --all-targets -- -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== cargo test"
if [ "${1:-}" = "--ignored" ]; then
    cargo test --workspace --locked -- --include-ignored
else
    cargo test --workspace --locked
fi
# The Rerun recording (`rerun` feature of ssp-cli): its own clippy and tests, with the pinned
# viewer CLI (rerun-sdk 0.36.3) installed so that `rerun rrd verify` runs. On with
# SSP_RERUN_TESTS=1, which CI (.ci/run) sets; the SDK's first build takes ~20 minutes on 2
# cores, so a local `scripts/test.sh` leaves it off by default.
if [ "${SSP_RERUN_TESTS:-0}" = "1" ]; then
    echo "== rerun feature: clippy and tests"
    SSP_RERUN="$(bash scripts/setup-rerun.sh)"
    export SSP_RERUN
    cargo clippy -p ssp-cli --all-targets --features rerun --locked -- -D warnings
    cargo test -p ssp-cli --features rerun --locked --test rerun_cli --test workflow
fi
# `ssp experiment --emit slurm` through a real single-node Slurm (on with SSP_SLURM_TESTS=1:
# it installs Debian's slurm-wlm and munge when missing and runs daemons as root).
if [ "${SSP_SLURM_TESTS:-0}" = "1" ]; then
    echo "== slurm: the emitted job array through a local Slurm"
    bash scripts/slurm-test.sh
fi
# The repository-size policy (docs/ARCHITECTURE.md).
echo "== tree size"
bash scripts/tree-size.sh
# An installed binary runs the demo from an empty folder (on with SSP_INSTALL_CHECK=1, which CI
# sets).
if [ "${SSP_INSTALL_CHECK:-0}" = "1" ]; then
    echo "== install check"
    bash scripts/install-check.sh
fi
echo "== all checks passed in $(( $(date +%s) - start )) s"
