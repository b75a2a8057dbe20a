#!/usr/bin/env bash
# `ssp experiment --emit slurm` through a real Slurm (issue #24): a 2 sequences x 2 extractors x
# 3 runs grid with deterministic = true, once through the local single-node Slurm of
# scripts/slurm-local.sh and once locally; the two table2.json files must be equal. Then the
# array is submitted again: every task finds its run finished and skips it.
#
#   bash scripts/slurm-test.sh        # run by scripts/test.sh when SSP_SLURM_TESTS=1
#
# Starts the local Slurm (installing Debian's slurm-wlm and munge when missing: root) and
# stops it again unless it was already up. Prints the wall time of the grid through Slurm.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$SSP_ROOT"
cargo build --locked -p ssp-cli
ssp="$CARGO_TARGET_DIR/debug/ssp"

was_up=0
if [ -f "${SSP_SLURM_DIR:-/tmp/ssp-slurm}/slurmctld.pid" ] \
    && kill -0 "$(cat "${SSP_SLURM_DIR:-/tmp/ssp-slurm}/slurmctld.pid")" 2>/dev/null; then
    was_up=1
fi
bash scripts/slurm-local.sh start
eval "$(bash scripts/slurm-local.sh env)"
work="$(mktemp -d)"
cleanup() {
    rm -rf "$work"
    if [ "$was_up" = 0 ]; then bash scripts/slurm-local.sh stop; fi
}
trap cleanup EXIT

# Two rendered sequences (the tiny preset, procedural textures, two worlds) and ORB at two
# feature budgets: fast, and different enough for a Kruskal-Wallis p.
printf '[slam]\nfps = 10.0\n[orb]\nn_features = 1000\n' > "$work/orb1000.toml"
cat > "$work/grid.toml" <<EOF
name = "slurm-test"
runs = 3
deterministic = true
config = "$SSP_ROOT/configs/synthetic.toml"
[[sequence]]
name = "tiny-a"
synth = { preset = "tiny", seed = 1, frames = 24, procedural_textures = true }
[[sequence]]
name = "tiny-b"
mode = "mono"
synth = { preset = "tiny", seed = 2, procedural_textures = true }
[[extractor]]
name = "orb"
arch = "orb"
[[extractor]]
name = "orb1000"
arch = "orb"
config = "orb1000.toml"
EOF

echo "== locally"
"$ssp" -q experiment "$work/grid.toml" --out "$work/local"

echo "== through Slurm"
start=$(date +%s)
"$ssp" -q experiment "$work/grid.toml" --out "$work/slurm" --emit slurm
bash "$work/slurm/slurm/submit.sh"
wait_for_queue() {
    for _ in $(seq 1 600); do
        if [ -z "$(squeue -h -u "$(id -un)" 2>/dev/null)" ]; then return; fi
        sleep 1
    done
    echo "slurm-test: jobs still queued after 10 minutes" >&2
    squeue >&2
    exit 1
}
wait_for_queue
wall=$(( $(date +%s) - start ))
if [ ! -f "$work/slurm/table2.json" ]; then
    echo "slurm-test: no table2.json after the Slurm jobs; logs:" >&2
    tail -n 20 "$work"/slurm/slurm/logs/* >&2 || true
    exit 1
fi
python3 - "$work/local/table2.json" "$work/slurm/table2.json" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:])
assert a == b, f"the tables differ:\n{json.dumps(a, indent=1)}\n{json.dumps(b, indent=1)}"
runs = sum(len(g["runs"]) for s in a["sequences"].values() for g in s["ape"].values())
print(f"slurm-test: table2.json through Slurm equals the local one ({runs} runs)")
PY
echo "slurm-test: 12 runs through Slurm in $wall s (submission to the table)"

echo "== submitted again: finished runs are skipped"
bash "$work/slurm/slurm/submit.sh"
wait_for_queue
skipped=$(grep -l '^finished: ' "$work"/slurm/slurm/logs/*_*.out | wc -l)
if [ "$skipped" -lt 12 ]; then
    echo "slurm-test: only $skipped of 12 tasks skipped their finished run on resubmission" >&2
    exit 1
fi
echo "slurm-test: passed"
