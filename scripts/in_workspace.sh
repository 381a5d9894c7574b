# Sourced (not run) by the scripts that run project code: the repo root as working directory, the
# built workspace and venv (env.sh), DDS discovery on loopback only.
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
set +u  # the ROS setup files read unset variables
# shellcheck disable=SC1091
source scripts/env.sh
set -u
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
