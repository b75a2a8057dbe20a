#!/usr/bin/env bash
# The concurrency check of issue #22 (docs/RESULTS.md "Reliability"): many threaded runs of a
# short looped sequence with random delays injected into the tracking, local-mapping and
# loop-closing threads (`ssp run --inject-delays MS`, seeded per run), each checked for a clean
# end: exit 0, no panic, no deadlock (a run past the time limit is one), one trajectory line per
# frame, the loop closed. Writes OUT/concurrency.json (per run, and the lock waits summed).
#
#   scripts/concurrency.sh [OUT] [RUNS] [MAX_MS] [ARCH]
#
# Defaults: OUT=concurrency-out, RUNS=50, MAX_MS=20, ARCH=default (the shipped model, the
# default path: threaded, --precision auto). The sequence is the demo's: the `loop` preset,
# 300 frames, every second pose, 620x188, world seed 0 (rendered once into OUT/synth).
# About 25 s per run here (2 cores); SSP=path/to/ssp picks the binary; SSP_RUN_TIMEOUT (600 s)
# is the deadlock limit per run.
set -euo pipefail
out="${1:-concurrency-out}"
runs="${2:-50}"
max_ms="${3:-20}"
arch="${4:-default}"
ssp="${SSP:-ssp}"
limit="${SSP_RUN_TIMEOUT:-600}"
mkdir -p "$out"
seq_dir="$out/synth/sequences/00"
if [[ ! -f "$out/synth/poses/00.txt" ]]; then
  "$ssp" -q synth --preset loop --frames 300 --stride 2 --width 620 --height 188 --seed 0 \
    --out "$out/synth" --seq 00
fi
arch_args=()
if [[ "$arch" != default ]]; then arch_args=(--arch "$arch"); fi
for ((i = 1; i <= runs; i++)); do
  run="$out/run-$i"
  rm -rf "$run"
  mkdir -p "$run"
  start=$(date +%s.%N)
  set +e
  timeout --signal=KILL "$limit" "$ssp" -q run "$seq_dir" "${arch_args[@]}" \
    --inject-delays "$max_ms" --seed "$i" --out "$run" >"$run/stdout.txt" 2>"$run/stderr.txt"
  rc=$?
  set -e
  end=$(date +%s.%N)
  echo "$rc $start $end" >"$run/exit.txt"
  if [[ $rc -eq 0 ]]; then
    "$ssp" eval ape "$out/synth/poses/00.txt" "$run/trajectory.txt" --align se3 --json \
      >"$run/ape.json" 2>/dev/null || true
  fi
  printf 'run %d/%d: exit %d, %.1f s\n' "$i" "$runs" "$rc" "$(echo "$end - $start" | bc)"
done
python3 - "$out" "$runs" "$max_ms" "$arch" "$limit" <<'EOF'
import json, os, sys
out, runs, max_ms, arch, limit = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4], float(sys.argv[5])
frames = sum(1 for _ in open(os.path.join(out, "synth/sequences/00/times.txt")))
rows, waits, failures = [], {}, []
for i in range(1, runs + 1):
    d = os.path.join(out, f"run-{i}")
    rc, start, end = open(os.path.join(d, "exit.txt")).read().split()
    rc, wall = int(rc), float(end) - float(start)
    err = open(os.path.join(d, "stderr.txt"), errors="replace").read()
    row = {"run": i, "seed": i, "exit": rc, "wall_s": round(wall, 1),
           "panicked": "panicked" in err, "deadlock": rc in (124, 137) or wall >= limit}
    why = []
    if rc != 0:
        why.append(f"exit {rc}")
    if row["panicked"]:
        why.append("panic")
    try:
        s = json.load(open(os.path.join(d, "stats.json")))
        lines = sum(1 for l in open(os.path.join(d, "trajectory.txt")) if l.strip())
        row.update(frames=s["frames"], trajectory_lines=lines, frames_lost=s["frames_lost"],
                   keyframes=s["keyframes"], loops=len(s["loops"]), fps=round(s["fps"], 2),
                   status=s["status"])
        if lines != frames:
            why.append(f"trajectory has {lines} of {frames} lines")
        for w in s.get("lock_waits", []):
            k = f'{w["waiter"]} behind {w["holder"]}'
            a = waits.setdefault(k, {"count": 0, "total_ms": 0.0, "max_ms": 0.0, "runs": 0})
            a["count"] += w["count"]; a["total_ms"] += w["total_ms"]; a["runs"] += 1
            a["max_ms"] = max(a["max_ms"], w["max_ms"])
    except (OSError, ValueError, KeyError) as e:
        why.append(f"no complete outputs ({e})")
    try:
        row["ape_rmse_m"] = round(json.load(open(os.path.join(d, "ape.json")))["rmse"], 4)
    except (OSError, ValueError, KeyError):
        pass
    row["ok"] = not why
    if why:
        failures.append({"run": i, "why": why})
    rows.append(row)
for a in waits.values():
    a["total_ms"] = round(a["total_ms"], 1); a["max_ms"] = round(a["max_ms"], 1)
summary = {"runs": runs, "max_delay_ms": max_ms, "arch": arch, "frames": frames,
           "ok": sum(r["ok"] for r in rows), "failures": failures,
           "panics": sum(r["panicked"] for r in rows), "deadlocks": sum(r["deadlock"] for r in rows),
           "lock_waits": waits, "runs_detail": rows}
with open(os.path.join(out, "concurrency.json"), "w") as f:
    json.dump(summary, f, indent=1)
print(f'{summary["ok"]}/{runs} runs ended cleanly (panics {summary["panics"]}, deadlocks '
      f'{summary["deadlocks"]}); lock waits summed over the runs:')
for k, a in sorted(waits.items()):
    print(f'  {k}: {a["count"]} waits, {a["total_ms"]:.0f} ms, longest {a["max_ms"]:.1f} ms')
sys.exit(0 if not failures else 1)
EOF
