#!/usr/bin/env bash
# Continues (or starts) the CamVid label export of configs/train/export-camvid-cpu.toml
# (homographic adaptation with models/magicpoint/magicpoint.safetensors; resumable: existing
# label files are skipped). Lowest priority, 2 threads; run from the project root:
#   bash models/labels/run.sh [SSP_BINARY]
# Use a copy of the binary (cp target/debug/ssp /tmp/ssp-train) so rebuilds don't disturb it.
set -euo pipefail
SSP="${1:-target/debug/ssp}"
source ~/.cache/ssp-slam/env.sh
# glibc: no mmap for the large activations and no trimming, so that each step reuses the heap
# instead of page-faulting fresh memory (sys time 35 s -> 13 s per 4 steps, docs/RESULTS.md).
export RAYON_NUM_THREADS=2 OMP_NUM_THREADS=2 MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=68719476736
exec nice -n 19 "$SSP" -q train export-labels --recipe configs/train/export-camvid-cpu.toml \
  --threads 2 >>models/labels/export-camvid-120x160.log 2>&1
