"""The paper's trends (section IV) hold in the benchmarks' quick modes.

Runs ``benchmarks/paper_fig1.py``, ``paper_fig2.py`` and ``noisy_operator.py`` in
``--quick`` mode (each once, module-scoped) and checks:

* Fig. 1: the misprediction error falls with every feedback kind (last
  iteration's mean error below the first feedback iteration's, and below
  demonstrations only); cold and warm solves reach the same error; all solves converge.
* Fig. 1 also: warm starts need fewer evaluations than cold solves for preferences and
  star ratings (small appends, the node's regime), and no more for oracle values.
* Fig. 2: warm-started solves reach the same optimum and cost no more than 1.3x the
  cold evaluations when the feedback doubles per iteration (they are not faster
  there: a measured limitation, reported in benchmarks/README.md).
* Noisy operator: every solve is finite; the likelihood model beats the hard
  constraints under noise, its conflict list finds the wrong answers (precision at
  least twice the base rate, recall at least one half) and it learns the error rate.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import noisy_operator  # noqa: E402
import paper_fig1  # noqa: E402
import paper_fig2  # noqa: E402

pytestmark = pytest.mark.slow  # three benchmark runs of 10 to 35 s each


@pytest.fixture(scope="module")
def fig1():
    return paper_fig1.run(quick=True)


@pytest.fixture(scope="module")
def fig2():
    return paper_fig2.run(quick=True)


@pytest.fixture(scope="module")
def noisy():
    return noisy_operator.run(quick=True)


@pytest.mark.parametrize("kind", paper_fig1.KINDS)
def test_fig1_error_falls_with_feedback(fig1, kind):
    s = fig1["summary"][kind]
    assert len(s["n_items"]) >= 3
    assert s["last_error_mean"] < s["first_error_mean"], s
    assert s["last_error_mean"] < s["baseline_error_mean"], s
    assert all(math.isfinite(e) for e in s["error_cold"]["mean"] + s["error_warm"]["mean"])


@pytest.mark.parametrize("kind", paper_fig1.KINDS)
def test_fig1_cold_and_warm_agree_and_converge(fig1, kind):
    s = fig1["summary"][kind]
    assert s["not_converged"] == 0, (
        f"{s['not_converged']} of {s['solves']} {kind} solves did not converge"
    )
    assert s["max_error_diff_cold_warm"] < 0.02, s["max_error_diff_cold_warm"]


def test_fig1_multipliers_sparse_for_preferences(fig1):
    # the paper: ~60 of 10,000 preference multipliers non-zero; sparse already at 400
    nz = fig1["summary"]["preference"]["final_nonzero"]
    assert 0 < nz["max"] < nz["of_rows"] / 2, nz


@pytest.mark.parametrize("kind", ["preference", "star_rating"])
def test_fig1_warm_costs_less_than_cold(fig1, kind):
    """Fig. 1 adds feedback in small batches, as operators do: warm starts (the node's way) need fewer
    evaluations than solving from scratch (measured in quick mode: 0.77x preferences, 0.85x star
    ratings; the full run 0.48x the time for preferences).  Evaluation counts are deterministic."""
    s = fig1["summary"][kind]
    assert s["total_evaluations_warm"] < s["total_evaluations_cold"], s


def test_fig1_warm_costs_no_more_than_cold_for_oracle_values(fig1):
    """Oracle iterations add 5 equality rows that pin theta: every solve is short, warm or cold
    (measured quick: 3,035 vs 3,052 evaluations over 78 solves)."""
    s = fig1["summary"]["oracle"]
    assert s["total_evaluations_warm"] <= 1.1 * s["total_evaluations_cold"], s


def test_fig2_converges_and_agrees(fig2):
    s = fig2["summary"]
    assert s["iterations"] >= 2
    assert s["all_converged"], [(e["cold_status"], e["warm_status"]) for e in s["per_iteration"]]
    for e in s["per_iteration"]:
        assert abs(e["cold_error"] - e["warm_error"]) < 0.02, e


def test_fig2_warm_costs_no_more_than_cold(fig2):
    """Known limitation, measured: when each iteration *doubles* the feedback (1,000 + 1,000 more),
    a warm start needs about as many evaluations as a cold one (warm/cold 1.03 in quick mode, 1.04
    at 32x32): the old solution violates the new rows about as much as theta = 0 does.
    Guard against regressions with evaluation counts (deterministic), not seconds.  The node's
    regime -- small appends -- is where warm starts pay: see test_admm.py
    (test_warm_resolve_after_a_small_append_needs_far_fewer_evaluations)."""
    s = fig2["summary"]
    assert s["warm_evaluations_after_first"] <= 1.3 * s["cold_evaluations_after_first"], (
        f"warm {s['warm_evaluations_after_first']:.0f} evaluations vs cold {s['cold_evaluations_after_first']:.0f}"
    )


def _flat(x) -> list:
    return list(x) if isinstance(x, list) else [x]


def _cell(result, noise, setting, set_name):
    return next(
        c
        for c in result["summary"]["cells"]
        if c["noise"] == noise and c["setting"] == setting and c["set"] == set_name
    )


@pytest.mark.parametrize("set_name", list(noisy_operator.QUICK_SETS))
def test_noisy_every_solve_is_finite(noisy, set_name):
    for f in noisy["config"]["noise"]:
        for setting in noisy["config"]["settings"]:
            c = _cell(noisy, f, setting, set_name)
            if setting == "likelihood":
                assert c["converged"] == c["n"], c
            assert c["error"] is not None and all(
                math.isfinite(x) for x in _flat(c["error"]["mean"])
            ), c


@pytest.mark.parametrize("set_name", list(noisy_operator.QUICK_SETS))
def test_noisy_likelihood_beats_hard_constraints_under_noise(noisy, set_name):
    f = 0.2
    hard, lik = _cell(noisy, f, "hard", set_name), _cell(noisy, f, "likelihood", set_name)
    assert _flat(lik["error"]["mean"])[0] + 0.1 < _flat(hard["error"]["mean"])[0], (
        lik["error"],
        hard["error"],
    )


def test_noisy_likelihood_conflicts_find_the_wrong_answers(noisy):
    c = _cell(noisy, 0.2, "likelihood", "preference")["all"]
    assert c["precision"] >= 2 * c["base_rate"] and c["recall"] >= 0.5, c


def test_noisy_likelihood_learns_the_error_rate(noisy):
    est = _cell(noisy, 0.2, "likelihood", "preference")["noise_estimates"]["preference"]
    assert abs(est["learned"] - est["true"]) < 0.1, est
    for set_name in ("preference", "star_rating"):
        noisy_est = _cell(noisy, 0.2, "likelihood", set_name)["noise_estimates"][set_name]
        clean = _cell(noisy, 0.0, "likelihood", set_name)["noise_estimates"][set_name]
        # a rating moved by one star is partly explained by a lower rationality rather than as a lapse
        # (150 ratings: learned 0.06 of 0.2): only its direction is asserted
        assert clean["learned"] < 0.03 < noisy_est["learned"], (set_name, clean, noisy_est)
