# Source this file (bash) to use the built workspace: venv, ROS 2 prefix, built packages.
# Every process started from here talks DDS on loopback only.
_uav_ipp_repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export VIRTUAL_ENV="$_uav_ipp_repo/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
# shellcheck disable=SC1091
source "$_uav_ipp_repo/ros2_ws/install/setup.bash"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# ... and Fast DDS's listening ports bound to 127.0.0.1 (why: the profile's own comment)
export FASTRTPS_DEFAULT_PROFILES_FILE="$_uav_ipp_repo/ros2_ws/src/uav_ipp_train/uav_ipp_train/bringup/fastdds_loopback.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="$FASTRTPS_DEFAULT_PROFILES_FILE"
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
unset _uav_ipp_repo
