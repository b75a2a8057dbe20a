#!/usr/bin/env bash
# The fuzzing harnesses at their full budget (issue #22): each reader of outside data and of the
# project's own files gets SSP_FUZZ_CASES mutated inputs (default here 200 000, seeded by SSP_FUZZ_SEED, default 22).
# The default test run (`scripts/test.sh`) runs the same harnesses with 300 inputs each.
# A panicking input is kept in target/fuzz-failures/ and the script fails.
#   bash scripts/fuzz.sh [CASES]
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$SSP_ROOT"
export SSP_FUZZ_CASES="${1:-${SSP_FUZZ_CASES:-200000}}"
echo "== fuzzing the readers: $SSP_FUZZ_CASES inputs each, seed ${SSP_FUZZ_SEED:-22}"
start=$(date +%s)
cargo test --locked --release -p ssp-datasets --test fuzz_readers -- --test-threads 2
echo "== dataset readers passed in $(( $(date +%s) - start )) s"
# Maps, vocabularies, scales, configs, recipes, weights (a fiftieth of the budget) and images
# (a fifth): tests/fuzz_files.rs.
cargo test --locked --release -p ssp-cli --test fuzz_files -- --test-threads 2
echo "== fuzzing passed in $(( $(date +%s) - start )) s"
