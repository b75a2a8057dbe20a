#!/usr/bin/env bash
# Continues (or starts) the shipped MagicPoint run: 1 libtorch thread, lowest priority, so that
# other work on the machine keeps the CPU. Run from the project root:
#   bash models/magicpoint/run.sh [SSP_BINARY]
# Progress: models/magicpoint/log.csv (CSV), models/magicpoint/train.log (stdout/stderr).
set -euo pipefail
SSP="${1:-target/debug/ssp}"
source ~/.cache/ssp-slam/env.sh
export RAYON_NUM_THREADS=1 OMP_NUM_THREADS=1
exec nice -n 19 "$SSP" -q train magicpoint --recipe configs/train/magicpoint.toml \
  --out models/magicpoint --resume --threads 1 >>models/magicpoint/train.log 2>&1
