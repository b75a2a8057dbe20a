#!/usr/bin/env bash
# Behaviour check of a refactor: renders the demo's sequence and the test sequences with two
# `ssp` binaries, runs each `--deterministic` with the default model, sp-v1 and ORB (stereo,
# monocular, a map saved and reloaded, the real KITTI raw sequence), and compares the rendered
# files and the trajectories byte for byte (`cmp`).
#   bash scripts/same-trajectories.sh OLD_SSP NEW_SSP OUT_DIR
# Build the old binary from a worktree of the old revision, e.g.
#   git worktree add ../old REV && (cd ../old && source scripts/env.sh && cargo build -p ssp-cli)
#   cp "$CARGO_TARGET_DIR/debug/ssp" /somewhere/ssp-old
# Exit 0 when every file is identical. Takes ~1 h on 2 cores (debug binaries).
set -euo pipefail
OLD="${1:?usage: same-trajectories.sh OLD_SSP NEW_SSP OUT_DIR}"
NEW="${2:?usage: same-trajectories.sh OLD_SSP NEW_SSP OUT_DIR}"
OUT="${3:?usage: same-trajectories.sh OLD_SSP NEW_SSP OUT_DIR}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
data="${SSP_DATA_DIR:-$root/../shared/data}"

runs() { # runs BIN DIR
    local bin=$1 dir=$2
    mkdir -p "$dir"
    sed 's/min_init_points = 500/min_init_points = 100/' "$root/configs/synthetic.toml" > "$dir/learned.toml"
    "$bin" -q synth --preset loop --frames 300 --stride 2 --width 620 --height 188 --out "$dir/demo-synth" --seq 00
    "$bin" -q synth --preset tiny --procedural-textures --out "$dir/tiny" --seq 00
    "$bin" -q synth --preset tiny --procedural-textures --frames 16 --out "$dir/tiny16" --seq 00
    local demo=$dir/demo-synth/sequences/00
    for a in default sp-v1 orb; do
        local arch=()
        [ "$a" != default ] && arch=(--arch "$a")
        "$bin" -q run "$demo" --config "$dir/learned.toml" --deterministic "${arch[@]}" --out "$dir/demo-$a"
    done
    "$bin" -q run "$dir/tiny/sequences/00" --config "$root/configs/synthetic.toml" --arch orb --deterministic --seed 7 --out "$dir/tiny-orb"
    "$bin" -q run "$dir/tiny/sequences/00" --config "$root/configs/synthetic.toml" --arch orb --mode mono --deterministic --out "$dir/tiny-orb-mono"
    "$bin" -q run "$dir/tiny16/sequences/00" --config "$dir/learned.toml" --deterministic --out "$dir/tiny16-default" --save-map "$dir/tiny16-default/map.sspmap"
    "$bin" -q run "$dir/tiny16/sequences/00" --config "$dir/learned.toml" --deterministic --out "$dir/tiny16-reload" --load-map "$dir/tiny16-default/map.sspmap"
    local raw=$data/kitti/raw_2011_09_26_drive_0001_sync_02
    "$bin" -q run "$raw" --mode mono --arch orb --deterministic --out "$dir/raw-orb-mono"
    "$bin" -q run "$raw" --mode mono --arch sp-v1 --detection-threshold 0.001 --deterministic --out "$dir/raw-spv1-mono"
}

runs "$OLD" "$OUT/old"
runs "$NEW" "$OUT/new"
bad=0
for d in demo-default demo-sp-v1 demo-orb tiny-orb tiny-orb-mono tiny16-default tiny16-reload raw-orb-mono raw-spv1-mono; do
    for f in trajectory.txt keyframes.txt; do
        if cmp -s "$OUT/old/$d/$f" "$OUT/new/$d/$f"; then echo "same  $d/$f"; else echo "DIFF  $d/$f"; bad=1; fi
    done
done
for s in demo-synth tiny tiny16; do
    if diff -q <(cd "$OUT/old/$s" && find . -type f | sort | xargs md5sum) \
               <(cd "$OUT/new/$s" && find . -type f | sort | xargs md5sum) >/dev/null; then
        echo "same  $s (every rendered file)"
    else
        echo "DIFF  $s"; bad=1
    fi
done
exit $bad
