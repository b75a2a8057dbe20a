#!/usr/bin/env bash
# The installed-binary check of the redesign: `cargo install --root DIR` (dev profile, to reuse
# the test build; `--release` is the same code), then `DIR/bin/ssp demo` from an empty folder.
# Passes when the demo runs, writes its summary, and took its models from beside the executable.
#   bash scripts/install-check.sh [FRAMES (default 40)]
# It renders the `tiny` preset (a curve: the evaluation's alignment needs one) at every pose.
set -euo pipefail
FRAMES="${1:-40}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
prefix="$(mktemp -d)"
empty="$(mktemp -d)"
trap 'rm -rf "$prefix" "$empty"' EXIT
bash "$root/scripts/install.sh" "$prefix" --debug
cd "$empty"
env -u SSP_MODELS "$prefix/bin/ssp" -q demo --preset tiny --stride 1 --frames "$FRAMES" --json > summary.out
python3 - "$empty/demo-out/summary.json" "$FRAMES" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
assert s["frames"] == int(sys.argv[2]), s["frames"]
assert s["registry"]["origin"] == "beside_executable", s["registry"]
assert s["model"]["arch"] == "ssp", s["model"]
print(f"install check: {s['frames']} frames, {s['keyframes']} keyframes, ATE {s['ate_rmse_m']:.3f} m, "
      f"models from {s['registry']['models']} ({s['registry']['origin']})")
PY
