#!/usr/bin/env bash
# Idempotent install of the Rerun viewer and CLI that match the SDK ssp links (rerun 0.36.3):
#   * a Python venv at $SSP_HOME/rerun-venv with `rerun-sdk==0.36.3` (ships the `rerun` binary:
#     viewer + `rerun rrd verify`), linked as $SSP_HOME/bin/rerun;
#   * with --screenshots: Debian `xvfb` and `mesa-vulkan-drivers`, so the viewer can render
#     headless (`xvfb-run -a rerun FILE.rrd --screenshot-to shot.png`).
# Prints the path of the `rerun` binary. A second run downloads nothing.
set -euo pipefail
RERUN_VERSION=0.36.3
SSP_HOME="${SSP_HOME:-$HOME/.cache/ssp-slam}"
VENV="$SSP_HOME/rerun-venv"
log() { printf '[setup-rerun] %s\n' "$*" >&2; }

if [ ! -x "$VENV/bin/rerun" ] || ! "$VENV/bin/python" -c "import rerun, sys; sys.exit(rerun.__version__ != '$RERUN_VERSION')" 2>/dev/null; then
    log "installing rerun-sdk==$RERUN_VERSION into $VENV"
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install -q --disable-pip-version-check "rerun-sdk==$RERUN_VERSION"
fi
mkdir -p "$SSP_HOME/bin"
ln -sf "$VENV/bin/rerun" "$SSP_HOME/bin/rerun"
# No usage reports from test machines.
"$VENV/bin/rerun" analytics disable >/dev/null 2>&1 || true

if [ "${1:-}" = "--screenshots" ]; then
    need=()
    for p in xvfb xauth mesa-vulkan-drivers; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
    done
    if ((${#need[@]})); then
        log "installing Debian packages: ${need[*]}"
        SUDO=""
        if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
    fi
fi
echo "$SSP_HOME/bin/rerun"
