#!/usr/bin/env bash
# Builds the "street" joint-training set of the CPU recipes (session 7): the 367 CamVid training
# frames plus 360 frames of the project's synthetic street renderer (`ssp synth`, photo textures,
# CamVid class ids), laid out as one folder per kind so that `ssp train joint` reads them:
#   datasets/generated/street-<H>x<W>/images/<stem>.png     (symlinks)
#   datasets/generated/street-<H>x<W>/semantic/<stem>.png   (symlinks; CamVid ids, 11 = void)
#   datasets/generated/street-<H>x<W>/keypoints/<stem>.txt  (symlinks to datasets/generated/labels/*)
#   datasets/generated/street-<H>x<W>/render/               (the rendered sequences)
# Renders: six sequences along KITTI 00's ground-truth path (../shared/data/kitti/poses/00.txt),
# world seeds 1..6, starting at poses 0, 750, ..., 3750, every 5th pose, 60 frames each, at the
# training size (so nothing is resampled). The demo's sequence is world seed 0 on the
# `tiny` preset: it stays out of the training set. Deterministic (seeded); idempotent.
# Usage (project root): bash scripts/street-set.sh [SSP_BINARY] [WIDTHxHEIGHT]
# The size (default 160x120) is the training size: the renders are made at it, and the folder is
# datasets/generated/street-<H>x<W> (e.g. street-240x320 for 320x240, session 8).
set -euo pipefail
SSP="${1:-target/release/ssp}"
SIZE="${2:-160x120}"
W="${SIZE%x*}"
H="${SIZE#*x}"
case "$W$H" in
  *[!0-9]*|"") echo "street-set.sh: size must be WIDTHxHEIGHT, got $SIZE" >&2; exit 2 ;;
esac
HW="${H}x${W}"
ROOT="datasets/generated/street-$HW"
CAMVID=../shared/data/camvid
mkdir -p "$ROOT/images" "$ROOT/semantic" "$ROOT/keypoints" "$ROOT/render" "$ROOT/synth-images"
for k in 1 2 3 4 5 6; do
  seq=$(printf '%02d' "$k")
  if [ ! -f "$ROOT/render/poses/$seq.txt" ]; then
    "$SSP" -q synth --preset kitti00 --out "$ROOT/render" --seq "$seq" --seed "$k" \
      --start $(( (k - 1) * 750 )) --frames 60 --stride 5 --width "$W" --height "$H"
  fi
  for f in "$ROOT/render/sequences/$seq/image_0/"*.png; do
    stem="synth${seq}_$(basename "$f" .png)"
    ln -sfn "$(realpath "$f")" "$ROOT/images/$stem.png"
    ln -sfn "$(realpath "$f")" "$ROOT/synth-images/$stem.png"
    ln -sfn "$(realpath "$ROOT/render/sequences/$seq/semantic_0/$(basename "$f")")" \
      "$ROOT/semantic/$stem.png"
  done
done
for f in "$CAMVID/train/"*.png; do
  b=$(basename "$f")
  ln -sfn "$(realpath "$f")" "$ROOT/images/$b"
  ln -sfn "$(realpath "$CAMVID/trainannot/$b")" "$ROOT/semantic/$b"
done
# Labels: at 160x120 CamVid's from export-camvid-cpu.toml and the renders' from
# export-street-cpu.toml; at 320x240 both from export-street-240x320-cpu.toml (run the export
# first for a complete set; missing label files are reported by `ssp train joint`).
for d in "datasets/generated/labels/camvid-$HW" "datasets/generated/labels/synth-$HW" "datasets/generated/labels/street-$HW"; do
  [ -d "$d" ] || continue
  for f in "$d"/*.txt; do
    [ -e "$f" ] || continue  # an empty folder (an export just started)
    ln -sfn "$(realpath "$f")" "$ROOT/keypoints/$(basename "$f")"
  done
done
echo "$ROOT: $(ls "$ROOT/images" | wc -l) images, $(ls "$ROOT/keypoints" | wc -l) label files"
