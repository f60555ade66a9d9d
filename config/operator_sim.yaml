# Parameters of the simulated operator station (operator_sim).  Load with
#   ros2 run feedback_irl_ros operator_sim --ros-args --params-file config/operator_sim.yaml
/**:
  ros__parameters:
    # Must be the learner's world model.
    mdp: "gridworld:8"
    # Seed of the hidden true reward (uniform in [0, 100] per feature) and of the sampling.
    seed: 0
    # Messages per second of each kind (changeable at run time).
    demonstration_rate: 0.5
    preference_rate: 5.0
    star_rating_rate: 2.0
    oracle_rate: 1.0
    # Fraction of deliberately wrong answers (reversed preferences, wrong ratings/values).
    contradiction_fraction: 0.0
    # Length of the compared / rated / valued segments; 0 = the MDP horizon.
    segment_length: 0
    # Highest star rating used; must not exceed the learner's max_stars.
    max_stars: 10
    # Station name written into every message ("" = the node name, or the signing key's station).
    source: ""
    # Ed25519 private key (STATION.key from `python -m feedback_irl_ros keygen`) to sign every
    # message with ("" = unsigned); docs/signing.md.
    signing_key: ""
    # Stop after this many messages in total (0 = never).
    max_messages: 0
    # Start publishing only when the learner subscribes to every feedback topic.
    wait_for_learner: true
