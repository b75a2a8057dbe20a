#!/usr/bin/env bash
# Idempotent creation of the Python venv for the PyTorch side of `ssp bench extract --python`
# (benches/superpoint_torch_bench.py): torch 2.13.0 (the libtorch version tch 0.26 uses, so both
# sides run the same oneDNN), numpy and pillow, in $SSP_HOME/bench-venv
# (default ~/.cache/ssp-slam/bench-venv). Prints the interpreter's path on stdout.
#
# torch: the CPU-only build `torch==2.13.0+cpu` from PyTorch's own wheel index (about 200 MB);
# if that index cannot be reached, the PyPI `torch==2.13.0` wheel (a CUDA build that runs on the
# CPU too, with its CUDA dependency wheels: several GB). Set SSP_BENCH_TORCH_INDEX=pypi to go to
# PyPI directly. A second run checks the venv and downloads nothing.
#
# Usage: py=$(bash scripts/bench-setup.sh) && ssp bench extract --python "$py"
set -euo pipefail

TORCH_VERSION=2.13.0
CPU_INDEX=https://download.pytorch.org/whl/cpu
SSP_HOME="${SSP_HOME:-$HOME/.cache/ssp-slam}"
VENV="$SSP_HOME/bench-venv"
PY="$VENV/bin/python"

log() { printf '[bench-setup] %s\n' "$*" >&2; }

venv_ok() {
    [ -x "$PY" ] && "$PY" - "$TORCH_VERSION" <<'CHECK' >/dev/null 2>&1
import sys
import numpy  # noqa: F401
import PIL  # noqa: F401
import torch
sys.exit(0 if torch.__version__.split("+")[0] == sys.argv[1] else 1)
CHECK
}

if venv_ok; then
    log "venv ready: $VENV (torch $TORCH_VERSION)"
    echo "$PY"
    exit 0
fi

mkdir -p "$SSP_HOME"
if [ ! -x "$PY" ]; then
    log "creating $VENV"
    python3 -m venv "$VENV"
fi
"$PY" -m pip install --quiet --upgrade pip >&2
"$PY" -m pip install --quiet numpy pillow >&2
installed=""
if [ "${SSP_BENCH_TORCH_INDEX:-cpu}" != pypi ]; then
    log "installing torch==$TORCH_VERSION+cpu from $CPU_INDEX"
    if "$PY" -m pip install --quiet --retries 1 --timeout 15 --index-url "$CPU_INDEX" \
        "torch==$TORCH_VERSION+cpu" >&2; then
        installed=cpu
    else
        log "the CPU wheel index is not reachable; falling back to PyPI"
    fi
fi
if [ -z "$installed" ]; then
    log "installing torch==$TORCH_VERSION from PyPI (with its CUDA dependency wheels)"
    "$PY" -m pip install --quiet "torch==$TORCH_VERSION" >&2
fi
if ! venv_ok; then
    log "torch $TORCH_VERSION, numpy or pillow still not importable from $PY"
    exit 1
fi
log "venv ready: $VENV"
echo "$PY"
