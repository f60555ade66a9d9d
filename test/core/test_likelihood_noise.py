"""The likelihood model's noise estimates and conflicts (``likelihood/noise.py``, ``report.py``).

Planted error rates and noise scales are recovered; surprising answers are conflicts, answers at
the learned error rate are not.
"""

from __future__ import annotations

import itertools

import numpy as np
from likelihood_cases import LIKELIHOOD, case_feedback, star_edges

from feedback_irl_ros.core import (
    FeedbackItem,
    FeedbackSet,
    gridworld,
    solve,
)
from feedback_irl_ros.core.feedback import segment_feature_counts
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.sampling import sample_trajectories, uniform_policy
from feedback_irl_ros.sim.feedback_items import SyntheticOperator


# ----------------------------------------------------------------------------- noise
def _planted(mdp, theta, eps, beta, n, rng, source="op"):
    """Preferences from the lapse model itself: P(a > b) = eps/2 + (1 - eps) sigmoid(beta (r_a - r_b))."""
    trajs = sample_trajectories(mdp, uniform_policy(mdp), 2 * n, rng)
    items, wrong = [], []
    for i in range(n):
        a = segment_feature_counts(mdp, trajs[2 * i].states, trajs[2 * i].actions)
        b = segment_feature_counts(mdp, trajs[2 * i + 1].states, trajs[2 * i + 1].actions)
        if a.dot(theta) < b.dot(theta):
            a, b = b, a  # a is the better one; reporting b is a wrong answer
        margin = beta * (a.dot(theta) - b.dot(theta))
        p = eps / 2 + (1 - eps) / (1 + np.exp(-margin))
        if rng.random() > p:
            a, b = b, a
            wrong.append(i)
        items.append(FeedbackItem("preference", (a, b), item_id=f"{source}{i}", source=source))
    return items, wrong


def _demonstrated(n: int, seed: int, high: float, n_demos: int):
    """gridworld(n), a hidden reward uniform in [0, high) and a feedback set of ``n_demos``
    demonstrations of it; returns (mdp, theta, rng, operator, feedback set), the operator
    and the tests drawing on the same ``rng``."""
    mdp = gridworld(n)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, high, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(n_demos, policy_for_reward(mdp, theta)))
    return mdp, theta, rng, op, fb


def test_recovers_a_planted_error_rate_and_noise_scale():
    mdp, theta, rng, op, fb = _demonstrated(6, seed=21, high=3, n_demos=30)
    noisy, wrong = _planted(mdp, theta, eps=0.3, beta=1.0, n=1500, rng=rng, source="noisy")
    careful, _ = _planted(mdp, theta, eps=0.02, beta=1.0, n=1500, rng=rng, source="careful")
    fb.extend(noisy)
    fb.extend(careful)
    for o in op.oracle(200):
        fb.add(FeedbackItem("oracle", o.counts, o.value + rng.normal(0, 2.0), source="meter"))
    result = solve(mdp, fb, LIKELIHOOD)
    assert result.success
    est = {(n.kind, n.source): n for n in result.noise}
    noisy_est, careful_est = est[("preference", "noisy")], est[("preference", "careful")]
    assert noisy_est.error_rate_interval[0] < 0.3 < noisy_est.error_rate_interval[1]
    assert abs(noisy_est.error_rate - 0.3) < 0.08 and careful_est.error_rate < 0.08
    assert 0.5 < noisy_est.rationality < 2.0 and 0.5 < careful_est.rationality < 2.0
    sigma = est[("oracle", "meter")]
    assert sigma.noise_scale_interval[0] < 2.0 < sigma.noise_scale_interval[1]
    # the wrong answers of the noisy source come first among its conflicts, well above its base rate
    flagged = {c.index for c in result.conflicts if c.kind == "preference" and c.index < 1500}
    assert flagged and len(flagged & set(wrong)) / len(flagged) > 2 * len(wrong) / 1500
    probs = [c.probability for c in result.conflicts]
    assert probs == sorted(probs)
    assert all(c.error_probability > 0.5 for c in result.conflicts)


def test_ratings_moved_far_from_their_level_are_conflicts(world):
    """Ratings moved by 3-4 stars are flagged: their predictive probability integrates over the
    distance to the cut points, which the cut points' covariance with ``theta`` keeps well known
    (with the variance of the reward alone, a reward level shifted by a constant, which the cut points
    follow, blurred every rating: none of 125 moved ratings was flagged on the noisy-operator study's
    seed 0)."""
    mdp, theta = world
    rng = np.random.default_rng(30)
    op = SyntheticOperator(mdp, theta, rng)
    items = list(op.demonstrations(3, policy_for_reward(mdp, theta)))
    stars, _ = op.star_ratings(150, max_stars=5, bin_edges=star_edges(world))
    moved = set()
    for i, item in enumerate(stars):
        value = item.value
        if i % 10 == 0 and (value <= 1 or value >= 5):
            value, _ = (5 if value <= 1 else 1), moved.add(i)
        items.append(FeedbackItem("star_rating", item.counts, value, source="r"))
    fb = FeedbackSet(mdp.n_features)
    fb.extend(items)
    result = solve(mdp, fb, LIKELIHOOD)
    flagged = {c.index for c in result.conflicts if c.kind == "star_rating"}
    assert len(moved) >= 5
    assert len(flagged & moved) >= 0.6 * len(moved)
    assert len(flagged & moved) >= 0.8 * len(flagged)


def test_without_demonstrations_the_first_preference_source_is_the_reference(world):
    fb, _ = case_feedback(world, n_demos=0, n_oracle=0, flip=0.1, seed=9)
    result = solve(world[0], fb, LIKELIHOOD)
    assert result.success and np.all(np.isfinite(result.theta))
    ref = [n for n in result.noise if n.fixed]
    assert len(ref) == 1 and ref[0].kind == "preference" and ref[0].rationality == 1.0
    assert ref[0].rationality_interval is None
    assert all(not n.fixed for n in result.noise if n is not ref[0])


def test_clean_consistent_feedback_has_no_conflicts_and_no_nan(world):
    fb, _ = case_feedback(world, n_pref=200, n_star=80, n_oracle=30, seed=10)
    result = solve(world[0], fb, LIKELIHOOD)
    assert result.success
    assert not result.conflicts
    for est in result.noise:
        if est.error_rate is not None:
            assert est.error_rate < 0.05
    for value in (result.objective, result.gradient_reward, result.gradient_noise):
        assert np.isfinite(value)


def test_more_consistent_feedback_does_not_raise_the_error():
    # the constraints model's error rose with more consistent feedback (its zero margins carry no scale);
    # the likelihood model's scale comes from the demonstrations and the rationality prior
    from feedback_irl_ros.core.metrics import misprediction_error

    mdp, theta, _, op, fb = _demonstrated(8, seed=31, high=100, n_demos=2)
    errors, state = [], None
    for n in (100, 200, 400, 800):
        fb.extend(op.preferences(n - fb.preferences.n_rows))
        result = solve(mdp, fb, LIKELIHOOD, state=state)
        assert result.success
        state = result.state
        errors.append(misprediction_error(mdp, result.theta, theta))
    assert errors[-1] < errors[0]
    assert all(b <= a + 0.03 for a, b in itertools.pairwise(errors)), errors
