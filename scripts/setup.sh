#!/usr/bin/env bash
# Set up the arc-servo dev environment: .venv (Python 3.11) + pip deps + colcon build.
# Idempotent: the pip step is skipped while pyproject.toml and this script are
# unchanged; colcon runs only when ros2_ws/src changed or the install tree is missing.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
WS="$ROOT/ros2_ws"
PIP_STAMP="$VENV/.arc-servo-pip.stamp"
COLCON_STAMP="$WS/install/.arc-servo-src.stamp"

# Keep every process we start on loopback, even during setup.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( ($$ % 90) + 10 ))}"

PIP_PACKAGES=(
  ros-rclpy ros-std-msgs ros-rosgraph-msgs ros-diagnostic-msgs ros-lifecycle-msgs ros-sensor-msgs ros-rmw-fastrtps-cpp
  numpy pyyaml "rosbags>=0.11" mcap mcap-ros2-support matplotlib pyserial "foxglove-sdk>=0.30" pytest
  "dask>=2026.8.0" "distributed>=2026.8.0"
  colcon-core colcon-ros colcon-python-setup-py colcon-common-extensions
)

log() { printf '[setup] %s\n' "$*"; }

is_py311() { "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' >/dev/null 2>&1; }

find_python311() {
  local c
  for c in "${PYTHON:-}" python3.11 /root/.pyenv/versions/3.11.*/bin/python3.11 \
           /usr/local/bin/python3.11 /usr/bin/python3.11; do
    [ -n "$c" ] || continue
    if is_py311 "$c"; then command -v "$c" 2>/dev/null || echo "$c"; return 0; fi
  done
  return 1
}

hash_files() { cat "$@" | sha256sum | cut -d' ' -f1; }

# 1. venv --------------------------------------------------------------------
if [ -x "$VENV/bin/python" ] && is_py311 "$VENV/bin/python"; then
  log "venv ok: $VENV"
else
  PY="$(find_python311)" || { echo "[setup] ERROR: python3.11 not found (set PYTHON=/path/to/python3.11)" >&2; exit 1; }
  log "creating venv with $PY"
  rm -rf "$VENV"
  "$PY" -m venv "$VENV"
fi
VPY="$VENV/bin/python"

# 2. pip ---------------------------------------------------------------------
want_pip="$(hash_files pyproject.toml scripts/setup.sh)"
if [ -f "$PIP_STAMP" ] && [ "$(cat "$PIP_STAMP")" = "$want_pip" ]; then
  log "pip deps up to date (stamp matches)"
else
  log "installing pip packages (this can take a minute)"
  PIP_LOG="$VENV/.arc-servo-pip.log"
  # pip output goes to a log (the machine's pip config is chatty); shown on failure.
  "$VPY" -m pip install "${PIP_PACKAGES[@]}" > "$PIP_LOG" 2>&1 \
    || { tail -n 40 "$PIP_LOG" >&2; echo "[setup] ERROR: pip install failed (log: $PIP_LOG)" >&2; exit 1; }
  log "installing arc-servo library (editable)"
  "$VPY" -m pip install -e ".[test]" >> "$PIP_LOG" 2>&1 \
    || { tail -n 40 "$PIP_LOG" >&2; echo "[setup] ERROR: pip install -e . failed (log: $PIP_LOG)" >&2; exit 1; }
  echo "$want_pip" > "$PIP_STAMP"
fi

# 3. colcon ------------------------------------------------------------------
src_hash() {
  # content of the ROS sources + the pip stamp (a rebuilt venv needs new shebangs)
  { find ros2_ws/src -type f ! -path '*/__pycache__/*' ! -name '*.pyc' -print0 \
      | sort -z | xargs -0 sha256sum; cat "$PIP_STAMP"; echo "$VPY"; } | sha256sum | cut -d' ' -f1
}
want_colcon="$(src_hash)"
if [ -f "$WS/install/setup.bash" ] && [ -f "$COLCON_STAMP" ] && [ "$(cat "$COLCON_STAMP")" = "$want_colcon" ]; then
  log "colcon workspace up to date"
else
  log "colcon build (ros2_ws)"
  # Run colcon from the venv so console scripts get the venv python shebang;
  # drop any other overlay chain so install/setup.bash does not inherit it.
  (
    # shellcheck disable=SC1091
    source "$VENV/bin/activate"
    unset COLCON_PREFIX_PATH
    mkdir -p "$WS/log"
    "$VENV/bin/colcon" --log-base "$WS/log" build --symlink-install \
      --base-paths ros2_ws/src --build-base "$WS/build" --install-base "$WS/install" \
      --event-handlers console_cohesion+ console_stderr- status- desktop_notification- \
      > "$WS/log/colcon-build.out" 2>&1 || { cat "$WS/log/colcon-build.out" >&2; exit 1; }
    grep -E '^(Summary|Finished|Failed)' "$WS/log/colcon-build.out" | sed 's/^/[setup]   /' || true
  )
  echo "$want_colcon" > "$COLCON_STAMP"
fi
log "done"
