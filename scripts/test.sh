#!/usr/bin/env bash
# Set up the environment (first run only) and run the test suite.
#
#   bash scripts/test.sh            everything: lint and type gates, the packaging check, every test (CI)
#   bash scripts/test.sh --quick    lint and type gates, then test/core, test/io and test/learner without
#                                   the tests marked slow (no DDS, no packaging check)
#   bash scripts/test.sh ARGS...    lint and type gates, then pytest ARGS over test/ (e.g. -k admm)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/scripts/setup_env.sh"
cd "$root"
quick=0
if [ "${1:-}" = "--quick" ]; then
  quick=1
  shift
fi
# DDS isolation: one domain per test run and worker (test/ros/conftest.py adds the worker's number),
# discovery on this host only.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FEEDBACK_IRL_TEST_DOMAIN_ID="${FEEDBACK_IRL_TEST_DOMAIN_ID:-$(( 100 + $$ % 100 ))}"
export ROS_DOMAIN_ID="$FEEDBACK_IRL_TEST_DOMAIN_ID"
# Two pytest-xdist workers: most tests are single-threaded numerics or wait on node processes, so the
# two cores each take one (FEEDBACK_IRL_TEST_JOBS=0 runs everything in this process).
jobs=(-n "${FEEDBACK_IRL_TEST_JOBS:-2}" --dist worksteal)
if [ "${FEEDBACK_IRL_TEST_JOBS:-2}" = 0 ]; then
  jobs=()
fi
export ROS_PYTHON_CHECK_FIELDS=1
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export MPLBACKEND=Agg
# The packaging check (scripts/check_package.py: colcon build, plain and --symlink-install, into scratch
# workspaces; the installed files; the installed learner started and stopped; a colcon test of the tests that
# look at the install) runs before a full run. A run with pytest arguments (e.g. -k NAME) skips it unless
# FEEDBACK_IRL_PACKAGE_CHECK=1; FEEDBACK_IRL_PACKAGE_CHECK=0 skips it always, and so does --quick.
# Lint, format and type gates first: they take seconds.
ruff check .
ruff format --check .
mypy feedback_irl_ros
if [ "$quick" = 1 ]; then
  exec python -m pytest test/core test/io test/learner -m "not slow" "${jobs[@]}" "$@"
fi
if [ "${FEEDBACK_IRL_PACKAGE_CHECK:-$([ $# -eq 0 ] && echo 1 || echo 0)}" = 1 ]; then
  python scripts/check_package.py
fi
exec python -m pytest test "${jobs[@]}" "$@"
