#!/usr/bin/env bash
# `make demo`: the simulated 4-UAV mission of the shipped mission YAML as a ROS 2 graph of separate
# processes (sim_node, comms_relay, 4 agent_nodes flying the shipped COMA policy), then its report and
# a rosbag2 (mcap) of the run. Setup has already run (make).
# Extra arguments go to the launcher, e.g. `bash scripts/demo.sh --planner lawnmower --set seed=3`.
# `--drivers` flies the same mission in drivers mode (pose and camera streams on their own clocks,
# kinematics, TF; docs/drivers.md) and writes the same run folder.
set -euo pipefail
# shellcheck source=scripts/in_workspace.sh
source "$(dirname "${BASH_SOURCE[0]}")/in_workspace.sh"
# ROS_DOMAIN_ID: the caller's if set, else the launcher leases a free one (printed) for the run.
mkdir -p runs
args=()
for arg in "$@"; do
  if [ "$arg" = --drivers ]; then args+=(--mode drivers); else args+=("$arg"); fi
done
exec python -m uav_ipp_train.bringup.mission_cli --mission ros2_ws/src/uav_ipp_agent/config/mission.yaml --runs-dir runs --record \
    --planner coma "${args[@]}"
