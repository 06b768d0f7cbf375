# shellcheck shell=bash
# Source me (bash):  source scripts/env.sh
# Activates .venv, sources the colcon overlay, and applies the project's
# network hygiene (loopback-only discovery, private ROS_DOMAIN_ID).
# Safe under `set -euo pipefail` callers; changes no shell options.

_arc_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_arc_venv="$_arc_root/.venv"

if [ ! -x "$_arc_venv/bin/python" ]; then
  echo "scripts/env.sh: $_arc_venv missing; run scripts/setup.sh first" >&2
  unset _arc_root _arc_venv
  return 1 2>/dev/null || exit 1
fi

# shellcheck disable=SC1091
source "$_arc_venv/bin/activate"

if [ -f "$_arc_root/ros2_ws/install/setup.bash" ]; then
  # colcon's scripts reference unset variables; relax nounset while sourcing.
  case $- in *u*) _arc_had_u=1; set +u ;; *) _arc_had_u=0 ;; esac
  # shellcheck disable=SC1091
  source "$_arc_root/ros2_ws/install/setup.bash"
  [ "$_arc_had_u" = 1 ] && set -u
  unset _arc_had_u
fi

# The ROS wheels keep their ament index in the venv prefix
# (.venv/share/ament_index/resource_index); the overlay only lists its own
# prefix, so append the venv prefix again.
case ":${AMENT_PREFIX_PATH:-}:" in
  *":$_arc_venv:"*) ;;
  *) export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$_arc_venv" ;;
esac
# PYTHONPATH: the overlay prepends its own entries; the venv's site-packages
# come from the venv interpreter. LD_LIBRARY_PATH: the ros-wheels-bootstrapper
# .pth re-execs python with the wheel library dirs, so nothing to add here.

export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
# 50 ms heartbeats instead of Fast DDS's 3 s (see the file); the launcher does the same.
_arc_xml="$_arc_root/ros2_ws/install/arc_servo_ros/share/arc_servo_ros/config/fastdds.xml"
if [ -z "${FASTDDS_DEFAULT_PROFILES_FILE:-}" ] && [ -f "$_arc_xml" ]; then
  export FASTDDS_DEFAULT_PROFILES_FILE="$_arc_xml"
fi
unset _arc_xml
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
unset ROS_LOCALHOST_ONLY   # deprecated; conflicts with the variable above
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  export ROS_DOMAIN_ID=$(( ($$ % 90) + 10 ))
else
  export ROS_DOMAIN_ID
  case "$ROS_DOMAIN_ID" in
    ''|*[!0-9]*) echo "scripts/env.sh: warning: ROS_DOMAIN_ID='$ROS_DOMAIN_ID' is not a number" >&2 ;;
    *) [ "$ROS_DOMAIN_ID" -le 101 ] || echo "scripts/env.sh: warning: ROS_DOMAIN_ID=$ROS_DOMAIN_ID > 101 (Fast DDS on Linux needs 0..101)" >&2 ;;
  esac
fi

unset _arc_root _arc_venv
