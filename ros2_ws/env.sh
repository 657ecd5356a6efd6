# Source me (bash): `source ros2_ws/env.sh`. Like a ROS 2 setup.bash: afterwards `slip`, the
# nodes and slip_msgs work in this shell. Run ros2_ws/bootstrap first (the README's commands do).
_slip_ws="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
if [ ! -f "$_slip_ws/.venv/bin/activate" ] || [ ! -f "$_slip_ws/install/local_setup.bash" ]; then
  echo "slip-stack: workspace not built yet; run $_slip_ws/bootstrap first" >&2
  return 1 2>/dev/null || exit 1
fi
# shellcheck disable=SC1091
source "$_slip_ws/.venv/bin/activate"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
# shellcheck disable=SC1091
source "$_slip_ws/install/local_setup.bash"
# the real ros2 tools' composition_interfaces, when SLIP_ROS2_TOOLS=DIR ros2_ws/bootstrap added them
if [ -f "$_slip_ws/ros2-tools/install/local_setup.bash" ]; then
  # shellcheck disable=SC1091
  source "$_slip_ws/ros2-tools/install/local_setup.bash"
fi
export LD_LIBRARY_PATH="$_slip_ws/install/slip_msgs/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export SLIP_WS="$_slip_ws"
export SLIP_ROOT="$(cd "$_slip_ws/.." && pwd)"
export SLIP_MODELS="${SLIP_MODELS:-$SLIP_ROOT/models}"
# Keep DDS discovery on this machine unless the user says otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export MPLBACKEND="${MPLBACKEND:-Agg}"
unset _slip_ws
