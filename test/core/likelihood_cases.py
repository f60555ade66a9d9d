"""Shared cases of the likelihood model's tests: a 5x5 world with a hidden reward, and feedback from it."""

from __future__ import annotations

import numpy as np

from feedback_irl_ros.core import FeedbackItem, FeedbackSet, SolverSettings, gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

#: The likelihood model with every other setting at its default.
LIKELIHOOD = SolverSettings(model="likelihood")


def make_world():
    """A 5x5 gridworld and a hidden reward, as ``(mdp, theta)``."""
    mdp = gridworld(5)
    rng = np.random.default_rng(11)
    theta = rng.uniform(0, 10, mdp.n_features)
    return mdp, theta


def star_edges(world) -> np.ndarray:
    """One star scale per world (quantiles of many returns), so that batches rate alike."""
    mdp, theta = world
    _, edges = SyntheticOperator(mdp, theta, np.random.default_rng(99)).star_ratings(
        2000, max_stars=5
    )
    return edges


def case_items(
    world,
    *,
    n_demos=3,
    n_pref=60,
    n_star=30,
    n_oracle=8,
    flip=0.0,
    seed=0,
    sources=("a", "b"),
    oracle_source="m",
    count_demo=False,
):
    """Feedback items from the hidden reward (a fraction ``flip`` of the preferences reversed)."""
    mdp, theta = world
    rng = np.random.default_rng(seed)
    op = SyntheticOperator(mdp, theta, rng)
    items = list(op.demonstrations(n_demos, policy_for_reward(mdp, theta)))
    if count_demo:  # one demonstration known only by its feature count
        items.append(
            FeedbackItem(
                "demonstration", op.demonstrations(1, policy_for_reward(mdp, theta))[0].counts
            )
        )
    injected = []
    for i, p in enumerate(op.preferences(n_pref)):
        a, b = p.counts
        if rng.random() < flip:
            a, b = b, a
            injected.append(i)
        items.append(
            FeedbackItem(
                "preference", (a, b), item_id=f"p{seed}-{i}", source=sources[i % len(sources)]
            )
        )
    stars, _ = op.star_ratings(n_star, max_stars=5, bin_edges=star_edges(world))
    items += [
        FeedbackItem("star_rating", s.counts, s.value, item_id=f"s{seed}-{i}", source="r")
        for i, s in enumerate(stars)
    ]
    items += [
        FeedbackItem("oracle", o.counts, o.value, item_id=f"o{seed}-{i}", source=oracle_source)
        for i, o in enumerate(op.oracle(n_oracle))
    ]
    return items, injected


def case_feedback(world, **kwargs):
    items, injected = case_items(world, **kwargs)
    fb = FeedbackSet(world[0].n_features)
    fb.extend(items)
    return fb, injected


def random_point(problem: LikelihoodProblem, rng) -> np.ndarray:
    x = problem.initial()
    k = problem.n_features
    x[:k] = rng.normal(0, 2, k)
    if problem.n_eta:
        x[problem.sl_eta] = np.sort(rng.normal(0, 15, problem.n_eta))
    noise = slice(problem.sl_eta.stop, problem.size)
    x[noise] += rng.normal(0, 0.4, problem.size - problem.sl_eta.stop)
    x[problem.fixed] = 0.0
    return x
