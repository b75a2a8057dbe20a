#!/usr/bin/env bash
# The size of the tracked tree (what a clone checks out, without .git), against the budget of
# the repository-size policy (docs/ARCHITECTURE.md). Prints the total and the largest files;
# exits 1 above the budget. SSP_TREE_BUDGET_MB overrides the budget.
#   bash scripts/tree-size.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
BUDGET_MB="${SSP_TREE_BUDGET_MB:-64}"
total=$(git ls-files -z | xargs -0 stat -c %s 2>/dev/null | awk '{s += $1} END {print s + 0}')
mb=$(awk -v b="$total" 'BEGIN {printf "%.1f", b / 1048576}')
echo "tracked tree: $mb MiB in $(git ls-files | wc -l) files (budget $BUDGET_MB MiB)"
# (awk keeps the first 8 lines and reads to the end: no early close, so no SIGPIPE under
# pipefail.)
git ls-files -z | xargs -0 stat -c '%s %n' 2>/dev/null | sort -rn |
    awk 'NR <= 8 {printf "  %6.1f MiB  %s\n", $1 / 1048576, $2}'
if awk -v b="$total" -v m="$BUDGET_MB" 'BEGIN {exit !(b > m * 1048576)}'; then
    echo "the tracked tree is above its budget of $BUDGET_MB MiB" >&2
    exit 1
fi
