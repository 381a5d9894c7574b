#!/usr/bin/env bash
# The project's test command (what `make test` and .ci/run execute after setup).
# Every ROS process it starts stays on loopback, on a ROS_DOMAIN_ID chosen for this run.
set -euo pipefail
# shellcheck source=scripts/in_workspace.sh
source "$(dirname "${BASH_SOURCE[0]}")/in_workspace.sh"
# Domain IDs 0..101 are safe on Linux; tests that start processes take further IDs from this base.
export UAV_IPP_TEST_DOMAIN_BASE=${UAV_IPP_TEST_DOMAIN_BASE:-$(( (RANDOM % 8) * 10 + 10 ))}
export ROS_DOMAIN_ID=$UAV_IPP_TEST_DOMAIN_BASE
export PYTHONHASHSEED=0
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
echo "run_tests: ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE"
set +e
python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "run_tests: error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
