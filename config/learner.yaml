# Parameters of the learner node (feedback_irl).  Load with
#   ros2 run feedback_irl_ros learner --ros-args --params-file config/learner.yaml
# or through launch/learner.launch.py.  "/**" matches the node under any namespace.
/**:
  ros__parameters:
    # World model: "gridworld:N" (the paper's N x N gridworld) or the path of an MDP .npz file.  Read-only.
    mdp: "gridworld:8"
    # Seconds between solver ticks; each tick runs one slice of at most solve_time_budget seconds.
    solve_period: 1.0
    solve_time_budget: 0.5
    # Solver settings (changeable at run time with `ros2 param set`).
    l2: 0.01
    rho: 30.0
    # Cap on the constraint multipliers: finite = contradictory feedback is fitted with an exact L1
    # penalty and reported as conflicts; 0 or negative = hard constraints (contradictions -> INFEASIBLE).
    multiplier_cap: 10.0
    eps_abs: 1.0e-4
    eps_rel: 1.0e-4
    # Highest accepted star rating (the lowest is 1).
    max_stars: 10
    # Durable feedback store: "default" = $XDG_DATA_HOME/feedback_irl_ros/feedback.sqlite3,
    # "none" = keep nothing across restarts, or a path.  Read-only.
    store_path: "default"
    # rosbag2 (MCAP) directory to record inputs and outputs into; "" = off.  Read-only.
    record_path: ""
