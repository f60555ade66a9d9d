"""The likelihood model's problem (``likelihood/problem.py``): appended equals fresh, appends cost the new items."""

from __future__ import annotations

import numpy as np
from likelihood_cases import case_items, random_point

from feedback_irl_ros.core import (
    FeedbackSet,
)
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem, _SourceGroups


def test_an_appended_problem_equals_a_fresh_one(world):
    items, _ = case_items(
        world, flip=0.1, seed=13, n_pref=40, n_star=20, n_oracle=6, count_demo=True
    )
    fb = FeedbackSet(world[0].n_features)
    held = LikelihoodProblem(world[0], fb, l2=0.001)
    rng = np.random.default_rng(0)
    for start in range(0, len(items), 7):  # batches that bring new sources and new star levels
        fb.extend(items[start : start + 7])
        appended, rebuilt = held.sync(fb)
        assert appended == len(items[start : start + 7]) and not rebuilt
        fresh = LikelihoodProblem(world[0], fb, l2=0.001)
        for name in (
            "pref_sources",
            "star_sources",
            "oracle_sources",
            "n_eta",
            "size",
            "n_levels",
            "n_trajectory_demos",
            "n_count_demos",
            "oracle_floor",
            "demo_scale",
        ):
            assert getattr(held, name) == getattr(fresh, name), name
        for name in (
            "pref_group",
            "star_group",
            "oracle_group",
            "levels",
            "star_level",
            "visits",
            "count_phi_hat",
            "fixed",
        ):
            np.testing.assert_array_equal(getattr(held, name), getattr(fresh, name), err_msg=name)
        x = random_point(fresh, rng)
        v1, g1 = held.evaluate(x)
        v2, g2 = fresh.evaluate(x)
        # the same arithmetic: both work on fb's own rows, visits are integer counts, and the oracle
        # floor's sum of squares (accumulated per batch) sees its 6 values in one batch in both
        assert v1 == v2 and np.array_equal(g1, g2)
    smaller = FeedbackSet(world[0].n_features)
    smaller.extend(items[:5])
    assert held.sync(smaller) == (5, True)  # not an extension: rebuilt


def test_an_append_costs_the_new_items_only(world):
    items, _ = case_items(world, n_pref=300, n_star=0, n_oracle=0, seed=14)
    fb = FeedbackSet(world[0].n_features)
    fb.extend(items[:-1])
    held = LikelihoodProblem(world[0], fb, l2=0.001)
    seen = []
    original = _SourceGroups.sync

    def counting(self, sources):
        n = original(self, sources)
        seen.append(n)
        return n

    _SourceGroups.sync = counting
    try:
        fb.extend(items[-1:])
        held.sync(fb)
    finally:
        _SourceGroups.sync = original
    assert sum(seen) == 1  # one source looked up, not 300
