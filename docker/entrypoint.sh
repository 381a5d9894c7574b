#!/usr/bin/env bash
# The workspace (venv, ROS prefix, built packages: scripts/env.sh) and every package's executables on PATH,
# then the given command, e.g. `agent_node --ros-args -r __ns:=/uav0 -p uav_id:=0`.
set -e
source /opt/uav_ipp/scripts/env.sh
for dir in /opt/uav_ipp/ros2_ws/install/*/lib/*/; do PATH="$dir:$PATH"; done
export PATH
# env.sh keeps discovery on loopback; a mission across hosts sets ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET.
export ROS_AUTOMATIC_DISCOVERY_RANGE=${UAV_IPP_DISCOVERY_RANGE:-LOCALHOST}
# The loopback-only Fast DDS profile of env.sh would cut such a mission off the network.
if [ "$ROS_AUTOMATIC_DISCOVERY_RANGE" != LOCALHOST ]; then
  unset FASTRTPS_DEFAULT_PROFILES_FILE FASTDDS_DEFAULT_PROFILES_FILE
fi
exec "$@"
