#!/usr/bin/env bash
# Set up the environment (first run only) and run the whole test suite.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/scripts/setup_env.sh"
cd "$root"
# DDS isolation: one domain per test run, discovery on this host only (conftest.py refines per process).
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( 100 + $$ % 100 ))}"
export ROS_PYTHON_CHECK_FIELDS=1
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export MPLBACKEND=Agg
exec python -m pytest test "$@"
