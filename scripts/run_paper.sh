#!/usr/bin/env bash
# Main job: set everything up (first time only), then run the paper scenario on the
# ROS 2 node graph and write bag, metrics.json and figures under bags/.
#   ./scripts/run_paper.sh                 # lockstep (reproduces the paper) and realtime runs
#   ./scripts/run_paper.sh realtime        # one mode only; extra args go to `arc-servo run`
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
# shellcheck disable=SC1091
source scripts/env.sh
modes=(lockstep realtime)
if [ $# -gt 0 ] && { [ "$1" = realtime ] || [ "$1" = lockstep ]; }; then modes=("$1"); shift; fi
stamp="$(date +%Y%m%d-%H%M%S)"
# A servo loop runs at realtime priority where it may (root or CAP_SYS_NICE).
prio=()
if chrt -f 1 true 2>/dev/null; then prio=(--rt-priority 50); fi
for mode in "${modes[@]}"; do
  echo "=== paper scenario, node graph, $mode ==="
  arc-servo run --mode "$mode" --scenario paper --bag "bags/paper_${mode}_${stamp}" "${prio[@]}" "$@"
done
