#!/usr/bin/env bash
# Continues (or starts) the joint run of models/NAME from configs/train/joint-NAME-cpu.toml at the
# lowest priority, with --resume; run from the project root after the label exports
# (models/labels/README.md). It first rebuilds the training set's folder of symlinks at the
# recipe's size (scripts/street-set.sh: idempotent, renders only what is missing).
#   bash scripts/train-joint.sh NAME [SSP_BINARY] [THREADS]
# STEPS=N in the environment trains to N steps in total instead of the recipe's `steps`, and
# PRECISION=bf16 runs the forward pass in CPU mixed precision (docs/RESULTS.md, "Session 8");
# the recipe, and so its hash in the checkpoint, stays the same: `--resume` accepts both.
# Use a copy of the binary (cp target/release/ssp /tmp/ssp-train) so rebuilds don't disturb it.
# Progress: models/NAME/log.csv (CSV, plots *.png), models/NAME/train.log (stdout/stderr).
# Stop it with SIGTERM: the checkpoint (every 25 steps) is written atomically, a resume loses
# at most the steps since the last one.
set -euo pipefail
NAME="${1:?usage: scripts/train-joint.sh NAME [SSP_BINARY] [THREADS]}"
SSP="${2:-target/debug/ssp}"
THREADS="${3:-2}"
RECIPE="configs/train/joint-$NAME-cpu.toml"
[ -f "$RECIPE" ] || { echo "no recipe $RECIPE" >&2; exit 2; }
source ~/.cache/ssp-slam/env.sh
# glibc: no mmap for the large activations and no trimming (see docs/RESULTS.md, Training).
export RAYON_NUM_THREADS="$THREADS" OMP_NUM_THREADS="$THREADS" MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=68719476736
# The set at the recipe's training size (`width` / `height` of its [joint] table).
W=$(sed -n 's/^width *= *\([0-9][0-9]*\).*/\1/p' "$RECIPE" | head -n 1)
H=$(sed -n 's/^height *= *\([0-9][0-9]*\).*/\1/p' "$RECIPE" | head -n 1)
bash scripts/street-set.sh "$SSP" "${W:-160}x${H:-120}" >/dev/null
exec nice -n 19 "$SSP" -q train joint --recipe "$RECIPE" \
  --out "models/$NAME" --resume --threads "$THREADS" ${STEPS:+--steps "$STEPS"} \
  ${PRECISION:+--precision "$PRECISION"} \
  >>"models/$NAME/train.log" 2>&1
