#!/usr/bin/env bash
# Continues (or starts) the joint run NAME from configs/train/joint-NAME-cpu.toml at the lowest
# priority, with --resume, in the folder OUT (default runs/NAME, not tracked: checkpoints, logs
# and plots stay out of the repository); run from the project root after the label exports
# (datasets/README.md, "Training labels"). It first rebuilds the training set's folder of symlinks at the
# recipe's size (scripts/street-set.sh: idempotent, renders only what is missing).
#   bash scripts/train-joint.sh NAME [SSP_BINARY] [THREADS]
# STEPS=N in the environment trains to N steps in total instead of the recipe's `steps`, and
# PRECISION=bf16 runs the forward pass in CPU mixed precision (docs/RESULTS.md, "Session 8");
# the recipe, and so its hash in the checkpoint, stays the same: `--resume` accepts both.
# Use a copy of the binary (cp target/release/ssp /tmp/ssp-train) so rebuilds don't disturb it.
# Progress: OUT/log.csv (CSV, plots *.png), OUT/train.log (stdout/stderr). To continue the run of
# a shipped model, put its last checkpoint in OUT first (checkpoints are not tracked; the ones of
# the shipped models are in the repository's history, models/README.md says how to get them).
# Ship a model by copying OUT's weights, log.csv and a README into models/NAME (ARCHITECTURE.md,
# the repository-size policy).
# Stop it with SIGTERM: the checkpoint (every 25 steps) is written atomically, a resume loses
# at most the steps since the last one.
set -euo pipefail
NAME="${1:?usage: scripts/train-joint.sh NAME [SSP_BINARY] [THREADS]}"
SSP="${2:-target/debug/ssp}"
THREADS="${3:-2}"
RECIPE="configs/train/joint-$NAME-cpu.toml"
OUT="${OUT:-runs/$NAME}"
[ -f "$RECIPE" ] || { echo "no recipe $RECIPE" >&2; exit 2; }
source ~/.cache/ssp-slam/env.sh
# glibc: no mmap for the large activations and no trimming (see docs/RESULTS.md, Training).
export RAYON_NUM_THREADS="$THREADS" OMP_NUM_THREADS="$THREADS" MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=68719476736
# The set at the recipe's training size (`width` / `height` of its [joint] table).
W=$(sed -n 's/^width *= *\([0-9][0-9]*\).*/\1/p' "$RECIPE" | head -n 1)
H=$(sed -n 's/^height *= *\([0-9][0-9]*\).*/\1/p' "$RECIPE" | head -n 1)
bash scripts/street-set.sh "$SSP" "${W:-160}x${H:-120}" >/dev/null
mkdir -p "$OUT"
exec nice -n 19 "$SSP" -q train joint --recipe "$RECIPE" \
  --out "$OUT" --resume --threads "$THREADS" ${STEPS:+--steps "$STEPS"} \
  ${PRECISION:+--precision "$PRECISION"} \
  >>"$OUT/train.log" 2>&1
