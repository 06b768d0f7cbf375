#!/usr/bin/env bash
# Run the test suite: ./scripts/test.sh [pytest args...]
# Sets up (scripts/setup.sh), sources scripts/env.sh and runs pytest, inside a
# private network namespace (unshare -n, loopback only) when possible.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

bash scripts/setup.sh

# Runs in the (possibly namespaced) shell: bring lo up if asked, source env, run pytest.
INNER='
  set -uo pipefail
  if [ "$1" = netns ]; then ip link set lo up || exit 97; fi
  shift
  source scripts/env.sh || exit 98
  export ARC_SERVO_REQUIRE_ROS=1
  echo "[test] ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE RMW_IMPLEMENTATION=$RMW_IMPLEMENTATION"
  exec python -m pytest "$@"
'

set +e
if [ "$(id -u)" = 0 ] && command -v unshare >/dev/null && command -v ip >/dev/null \
   && unshare -n true 2>/dev/null; then
  echo "[test] running pytest inside unshare -n (loopback only)"
  unshare -n bash -c "$INNER" inner netns "$@"
  rc=$?
else
  echo "[test] NOTE: unshare -n unavailable (needs root + util-linux + iproute2);" \
       "running without a network namespace (discovery still LOCALHOST-only)"
  bash -c "$INNER" inner plain "$@"
  rc=$?
fi
set -e

case $rc in
  0) echo "[test] OK" ;;
  5) echo "[test] FAIL: pytest collected no tests (exit 5)" >&2 ;;
  97) echo "[test] FAIL: could not bring up lo inside the namespace" >&2 ;;
  98) echo "[test] FAIL: sourcing scripts/env.sh failed" >&2 ;;
  *) echo "[test] FAIL: pytest exit status $rc" >&2 ;;
esac
exit "$rc"
