#!/usr/bin/env bash
# Run every benchmark under bench/ (bench_*.py). Each prints its figures and writes
# bench-results/<name>.json with the machine's CPU count and library versions.
set -euo pipefail
# shellcheck source=scripts/in_workspace.sh
source "$(dirname "${BASH_SOURCE[0]}")/in_workspace.sh"
export UAV_IPP_TEST_DOMAIN_BASE=${UAV_IPP_TEST_DOMAIN_BASE:-90}
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$UAV_IPP_TEST_DOMAIN_BASE}
status=0
shopt -s nullglob
benches=(bench/bench_*.py)
[ ${#benches[@]} -gt 0 ] || { echo "run_benchmarks: no benchmarks under bench/" >&2; exit 1; }
for bench in "${benches[@]}"; do
  echo "=== $bench"
  python "$bench" "$@" || { echo "run_benchmarks: $bench failed" >&2; status=1; }
done
exit $status
