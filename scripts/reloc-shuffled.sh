#!/usr/bin/env bash
# Relocalisation on real images (issue #22, item 5; docs/RESULTS.md "Reliability"): a monocular
# map of the real KITTI raw sample is saved, then the same frames are fed again in a shuffled
# order with that map loaded in localisation-only mode, so that no frame has a usable motion
# prior (each one follows an unrelated frame, as after a blackout). Counts the frames placed in
# the map and compares their poses with the first run's (the same map frame and scale).
#
#   scripts/reloc-shuffled.sh [OUT] [SEED] [EXTRA ssp run ARGS...]
#
# Defaults: OUT=reloc-shuffled-out, SEED=7, the shipped model on the default path; e.g.
# `scripts/reloc-shuffled.sh out 7 --arch orb` for ORB. SSP=path/to/ssp picks the binary.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
out="${1:-reloc-shuffled-out}"
seed="${2:-7}"
shift $(( $# > 2 ? 2 : $# ))
ssp="${SSP:-ssp}"
raw="${SSP_DATA_DIR:-$here/../shared/data}/kitti/raw_2011_09_26_drive_0001_sync_02"
mkdir -p "$out"
"$ssp" -q run "$raw" --mode mono "$@" --out "$out/map-run" --save-map "$out/map-run/map.sspmap"
python3 - "$raw" "$out/shuffled" "$seed" <<'EOF'
import os, random, shutil, sys
raw, dst, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
frames = sorted(f[:-4] for f in os.listdir(raw) if f.endswith(".jpg"))
order = list(range(len(frames)))
random.Random(seed).shuffle(order)
shutil.rmtree(dst, ignore_errors=True)
os.makedirs(dst)
shutil.copy(os.path.join(raw, "cam.txt"), dst)
poses = open(os.path.join(raw, "poses.txt")).read().splitlines()
with open(os.path.join(dst, "poses.txt"), "w") as f:
    for i, k in enumerate(order):
        os.symlink(os.path.realpath(os.path.join(raw, frames[k] + ".jpg")),
                   os.path.join(dst, f"{i:010d}.jpg"))
        f.write(poses[k] + "\n")
with open(os.path.join(dst, "order.txt"), "w") as f:
    f.write("\n".join(map(str, order)) + "\n")
EOF
"$ssp" -q run "$out/shuffled" --mode mono "$@" --load-map "$out/map-run/map.sspmap" \
  --localization-only --out "$out/shuffled-run"
python3 - "$out" <<'EOF'
import json, math, os, sys
out = sys.argv[1]
order = [int(l) for l in open(os.path.join(out, "shuffled/order.txt")) if l.strip()]
def poses(p):
    return [list(map(float, l.split())) for l in open(p) if l.strip()]
first = poses(os.path.join(out, "map-run/trajectory.txt"))
second = poses(os.path.join(out, "shuffled-run/trajectory.txt"))
s1 = json.load(open(os.path.join(out, "map-run/stats.json")))
s2 = json.load(open(os.path.join(out, "shuffled-run/stats.json")))
lost1, lost2 = set(s1["untracked_frames"]), set(s2["untracked_frames"])
relocalised = set(s2["relocalisations"])
errs, by = [], {"relocalisation": [], "tracking": []}
for i, k in enumerate(order):
    if i in lost2 or k in lost1:
        continue
    a, b = second[i], first[k]
    e = math.dist((a[3], a[7], a[11]), (b[3], b[7], b[11]))
    errs.append(e)
    by["relocalisation" if i in relocalised else "tracking"].append(e)
errs.sort()
# The map's length (first run), for the error's scale.
path = sum(math.dist((first[j][3], first[j][7], first[j][11]),
                     (first[j + 1][3], first[j + 1][7], first[j + 1][11])) for j in range(len(first) - 1))
res = {"frames": len(order), "placed": len(order) - len(lost2), "relocalised": len(s2["relocalisations"]),
       "compared": len(errs), "map_path_length": round(path, 3),
       "median_error": round(errs[len(errs) // 2], 4) if errs else None,
       "max_error": round(errs[-1], 4) if errs else None,
       "arch": s2["arch"], "keyframes_in_map": s1["keyframes"],
       # Per way of placing: count, median error, and how many are off by more than a tenth of
       # the map's length (a frame placed at the wrong place).
       "by": {k: {"frames": len(v), "median_error": round(sorted(v)[len(v) // 2], 4) if v else None,
                  "gross": sum(e > 0.1 * path for e in v)} for k, v in by.items()}}
json.dump(res, open(os.path.join(out, "reloc-shuffled.json"), "w"), indent=1)
print(json.dumps(res))
EOF
