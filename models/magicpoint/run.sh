#!/usr/bin/env bash
# Continues (or starts) the shipped MagicPoint run at the lowest priority, so that other work on
# the machine keeps the CPU. Run from the project root (use a copy of the binary, e.g.
# cp target/debug/ssp /tmp/ssp-train, so that rebuilds don't disturb it):
#   bash models/magicpoint/run.sh [SSP_BINARY] [THREADS (default 2)]
# Writes to OUT (default runs/magicpoint, not tracked); to continue the shipped run, put its last
# checkpoint there first (models/README.md). Progress: OUT/log.csv, OUT/train.log.
set -euo pipefail
SSP="${1:-target/debug/ssp}"
source ~/.cache/ssp-slam/env.sh
THREADS="${2:-2}"
OUT="${OUT:-runs/magicpoint}"
mkdir -p "$OUT"
# glibc: no mmap for the large activations and no trimming (see docs/RESULTS.md, Training).
export RAYON_NUM_THREADS="$THREADS" OMP_NUM_THREADS="$THREADS" MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=68719476736
exec nice -n 19 "$SSP" -q train magicpoint --recipe configs/train/magicpoint.toml \
  --out "$OUT" --resume --threads "$THREADS" >>"$OUT/train.log" 2>&1
