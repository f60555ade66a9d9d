#!/usr/bin/env bash
# Set up the environment (first run only) and run the main job: the learner node and a simulated
# operator station on the built-in 8x8 gridworld; progress on stdout, plots and a bag in out/demo/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/scripts/setup_env.sh"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export MPLBACKEND=Agg
exec python -m feedback_irl_ros demo "$@"
