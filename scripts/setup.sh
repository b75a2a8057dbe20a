#!/usr/bin/env bash
# Idempotent set-up of everything ssp-slam needs on a fresh Debian machine that has only the
# Rust toolchain and Python 3:
#   * Debian packages: OpenCV (dev), clang/libclang (for the `opencv` crate's binding generator),
#     pkg-config, g++ (torch-sys' and ssp-features' C++ shims, the latter the int8 operators);
#   * libtorch 2.13.0 (what `tch` 0.26 expects), taken from the PyTorch wheel on PyPI without the
#     multi-GB CUDA stack: we unpack only torch/lib/{libtorch_cpu,libtorch,libc10}.so, libgomp and the
#     headers, plus the two small CUDA runtime libraries that libtorch_cpu.so links against
#     (libcudart.so.13 and libcupti.so.13), at the RPATH layout `nvidia/cu13/lib` beside `torch/`.
# It writes the build environment to `$SSP_HOME/env.sh`, which the other scripts source.
# A second run takes seconds and downloads nothing.
set -euo pipefail

TORCH_VERSION=2.13.0
CUDART_VERSION=13.0.96
CUPTI_VERSION=13.0.85
SSP_HOME="${SSP_HOME:-$HOME/.cache/ssp-slam}"
LIBTORCH_ROOT="$SSP_HOME/libtorch-$TORCH_VERSION"
ENV_FILE="$SSP_HOME/env.sh"
mkdir -p "$SSP_HOME"

log() { printf '[setup] %s\n' "$*" >&2; }

# ---- Debian packages -----------------------------------------------------------------------
need_pkgs=()
for p in libopencv-dev clang libclang-dev pkg-config unzip g++; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need_pkgs+=("$p")
done
if ((${#need_pkgs[@]})); then
    log "installing Debian packages: ${need_pkgs[*]}"
    SUDO=""
    if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}" >/dev/null
fi

# ---- libtorch from the PyPI wheel ----------------------------------------------------------
if [ ! -f "$LIBTORCH_ROOT/.complete" ]; then
    log "fetching libtorch $TORCH_VERSION from the PyPI torch wheel (once)"
    tmp="$SSP_HOME/tmp-download"
    rm -rf "$tmp" "$LIBTORCH_ROOT"
    mkdir -p "$tmp"
    # The wheel's libraries do not depend on the Python version; ask for the cp311 build whatever
    # python3 this machine has.
    python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
        --platform manylinux_2_28_x86_64 -d "$tmp" "torch==$TORCH_VERSION"
    python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$tmp" \
        "nvidia-cuda-runtime==$CUDART_VERSION" "nvidia-cuda-cupti==$CUPTI_VERSION"
    mkdir -p "$LIBTORCH_ROOT.partial"
    (
        cd "$LIBTORCH_ROOT.partial"
        unzip -q -o "$tmp"/torch-"$TORCH_VERSION"-*.whl \
            'torch/lib/libtorch_cpu.so' 'torch/lib/libtorch.so' 'torch/lib/libc10.so' \
            'torch/lib/libgomp.so.1' 'torch/include/*' 'torch/version.py'
        for w in "$tmp"/nvidia_cuda_runtime-*.whl "$tmp"/nvidia_cuda_cupti-*.whl; do
            unzip -q -o "$w" 'nvidia/*'
        done
        # libtorch_cpu.so's RPATH contains $ORIGIN/../../nvidia/cu13/lib: place the two libraries
        # there, whatever sub-folder the wheels use.
        mkdir -p nvidia/cu13/lib
        find nvidia -name 'libcudart.so.13*' -exec cp -n {} nvidia/cu13/lib/ \;
        find nvidia -name 'libcupti.so.13*' -exec cp -n {} nvidia/cu13/lib/ \;
        test -e nvidia/cu13/lib/libcudart.so.13 || ln -sf "$(ls nvidia/cu13/lib/libcudart.so.13* | head -1 | xargs basename)" nvidia/cu13/lib/libcudart.so.13
        test -e nvidia/cu13/lib/libcupti.so.13 || ln -sf "$(ls nvidia/cu13/lib/libcupti.so.13* | head -1 | xargs basename)" nvidia/cu13/lib/libcupti.so.13
        # tch's build script links -lgomp from LIBTORCH/lib when present.
        ln -sf libgomp.so.1 torch/lib/libgomp.so
    )
    mv "$LIBTORCH_ROOT.partial" "$LIBTORCH_ROOT"
    touch "$LIBTORCH_ROOT/.complete"
    rm -rf "$tmp"
fi

LIBTORCH_DIR="$LIBTORCH_ROOT/torch"
cat > "$ENV_FILE.tmp" <<ENV
# Written by scripts/setup.sh; sourced by scripts/test.sh and scripts/demo.sh.
export LIBTORCH="$LIBTORCH_DIR"
export LIBTORCH_INCLUDE="$LIBTORCH_DIR"
export LIBTORCH_LIB="$LIBTORCH_DIR"
export LIBTORCH_BYPASS_VERSION_CHECK=1
export LD_LIBRARY_PATH="$LIBTORCH_DIR/lib:$LIBTORCH_ROOT/nvidia/cu13/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
# Fewer page faults in libtorch's allocator-heavy inference (measured: ~30 % faster forward).
export GLIBC_TUNABLES="\${GLIBC_TUNABLES:-glibc.malloc.hugetlb=1}"
ENV
mv "$ENV_FILE.tmp" "$ENV_FILE"
log "environment written to $ENV_FILE"
