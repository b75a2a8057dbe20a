#!/usr/bin/env bash
# Installs the `ssp` binary under PREFIX (cargo install --root PREFIX) and beside it, in
# PREFIX/share/ssp-slam/, the tracked models and vocabularies it looks up there
# (crates/app/src/registry.rs), so the installed binary needs neither this clone nor its paths.
#   bash scripts/install.sh PREFIX [--debug] [--features rerun]
# Without this script, `cargo install --path crates/cli --root PREFIX` gives a binary that finds
# its models in the source tree it was built from (and says so).
set -euo pipefail
PREFIX="${1:?usage: scripts/install.sh PREFIX [cargo install options, e.g. --debug]}"
shift
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$SSP_ROOT"
mkdir -p "$PREFIX"
PREFIX="$(cd "$PREFIX" && pwd)"
cargo install --locked --path crates/cli --root "$PREFIX" "$@"
share="$PREFIX/share/ssp-slam"
rm -rf "$share.partial"
mkdir -p "$share.partial"
git ls-files -z models vocab | tar -c --null -T - | tar -x -C "$share.partial"
rm -rf "$share"
mv "$share.partial" "$share"
echo "installed $PREFIX/bin/ssp with its models in $share"
