#!/usr/bin/env bash
# The street images the shipped models' int8 scales are calibrated on (docs/RESULTS.md "int8 in
# SLAM"), as links in one folder, then the calibration:
#
#   scripts/int8-calibration-set.sh OUT [MODEL_DIR]
#
# - 41 CamVid training frames (every 9th of ../shared/data/camvid/train, real street scenes);
# - the 6 real KITTI frames of ../shared/data/kitti/frames;
# - 24 frames rendered along the real KITTI 00 camera path at 1241x376 with world seed 3 (not
#   the seed of the validation sequences), poses 1000, 1100, ..., 3300 (none of the first 500,
#   which `ssp bench slam` and the validation runs use).
# Every image is resized to 1241x376 (KITTI's size) and the 99.999th percentile of each ReLU
# output maps to 255 (`ssp weights calibrate`'s default).
#
# With MODEL_DIR (default models/ssp-uncertainty-240x320) it writes MODEL_DIR/int8.scales.json;
# validate it with configs/experiments/int8-validation.toml and `ssp weights int8-accept`.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
out="${1:?usage: scripts/int8-calibration-set.sh OUT [MODEL_DIR]}"
model="${2:-$here/models/ssp-uncertainty-240x320}"
data="${SSP_DATA_DIR:-$here/../shared/data}"
ssp="${SSP:-ssp}"
mkdir -p "$out/images"
i=0
for f in "$data"/camvid/train/*.png; do
  if (( i % 9 == 0 )); then ln -sf "$(realpath "$f")" "$out/images/camvid-$(basename "$f")"; fi
  i=$((i + 1))
done
for f in "$data"/kitti/frames/*.png; do
  ln -sf "$(realpath "$f")" "$out/images/kitti-$(basename "$f")"
done
"$ssp" -q synth --preset kitti00 --seed 3 --frames 24 --start 1000 --stride 100 \
  --out "$out/render" --seq 00
for f in "$out"/render/sequences/00/image_0/*.png; do
  ln -sf "$(realpath "$f")" "$out/images/k00r-$(basename "$f")"
done
weights=$(ls "$model"/*.safetensors | head -1)
arch=$(basename "$weights" .safetensors)
"$ssp" -q weights calibrate --arch "$arch" --weights "$weights" --images "$out/images" \
  --out "$model/int8.scales.json" --width 1241 --height 376
echo "calibrated $model/int8.scales.json on $(ls "$out/images" | wc -l) images"
