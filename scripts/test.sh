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
echo "== all checks passed in $(( $(date +%s) - start )) s"
