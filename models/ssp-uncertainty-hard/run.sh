#!/usr/bin/env bash
# Continues (or starts) the `ssp-uncertainty-hard` fine-tuning run (configs/train/joint-ssp-uncertainty-hard-cpu.toml) at the
# lowest priority; run from the project root after the label exports (models/labels/README.md) and
# scripts/street-set.sh (the training set's folder of symlinks):
#   bash models/ssp-uncertainty/run.sh [SSP_BINARY] [THREADS]
# Use a copy of the binary (cp target/debug/ssp /tmp/ssp-train) so rebuilds don't disturb it.
# Progress: models/ssp-uncertainty-hard/log.csv (CSV, plots *.png), models/ssp-uncertainty-hard/train.log (stdout/stderr).
# Stop it with SIGTERM: the checkpoint (every 25 steps) is written atomically, a resume loses
# at most the steps since the last one.
set -euo pipefail
SSP="${1:-target/debug/ssp}"
THREADS="${2:-2}"
source ~/.cache/ssp-slam/env.sh
# glibc: no mmap for the large activations and no trimming (see docs/RESULTS.md, Training).
export RAYON_NUM_THREADS="$THREADS" OMP_NUM_THREADS="$THREADS" MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=68719476736
# The training set (idempotent: renders only what is missing, refreshes the symlinks).
bash scripts/street-set.sh "$SSP" >/dev/null
exec nice -n 19 "$SSP" -q train joint --recipe configs/train/joint-ssp-uncertainty-hard-cpu.toml \
  --out models/ssp-uncertainty-hard --resume --threads "$THREADS" >>models/ssp-uncertainty-hard/train.log 2>&1
