"""Simulated operators without ROS: one hidden-reward labeller and the feedback made with it.

* :mod:`.labeller`: :class:`~.labeller.HiddenRewardLabeller`, the one place that turns
  sampled trajectories into preferences, star ratings (a scale from return quantiles),
  oracle values and demonstrations, with the deliberate errors of a noisy operator;
* :mod:`.feedback_items`: the same answers as core feedback items, in batches (tests, benchmarks);
* :mod:`.synthetic_messages`: as wire-format message bodies, one per call (example, committed bags);
* :mod:`.operator`: the simulated operator station's hidden reward and message texts;
* :mod:`.evaluation`: the station's evaluation of a learner's policy.

Uses :mod:`feedback_irl_ros.core` and :mod:`feedback_irl_ros.io` (message encoding); the core
never imports this package.
"""
