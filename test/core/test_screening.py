"""Safe screening of constraint rows (core/screening.py): exact inside its ball, wider when left.

The claims checked here:

* a screened row stays inactive (``h <= 0``) everywhere in the ball;
* inside the ball an evaluation over the working rows equals one over every row
  (value, gradient, multipliers), also with a multiplier cap and equality rows;
* an iterate that leaves the ball is evaluated over every row and screened again, wider;
* screened and unscreened solves, cold and warm, reach the same optimum.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from feedback_irl_ros.core.feedback import FeedbackSet
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.solvers import SolverSettings, solve
from feedback_irl_ros.core.solvers.constraints.screening import Radii
from feedback_irl_ros.core.solvers.constraints.workspace import Workspace as _Workspace
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

RHO = 30.0


def feedback(n: int, seed: int, n_pref: int, n_star: int, n_oracle: int = 0) -> tuple:
    mdp = gridworld(n, horizon=10)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 100.0, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fs = FeedbackSet(mdp.n_features)
    fs.extend(op.demonstrations(3, policy_for_reward(mdp, theta)))
    fs.extend(op.preferences(n_pref))
    stars, edges = op.star_ratings(n_star)
    fs.extend(stars)
    if n_oracle:
        fs.extend(op.oracle(n_oracle, length=3))
    return mdp, fs, op, rng, edges


def screened_workspace(settings: SolverSettings, seed: int) -> tuple:
    """A workspace screened around a solution (so most rows are slack), and a ball of a useful size."""
    mdp, fs, _, rng, _ = feedback(6, seed, 300, 150, n_oracle=4)
    res = solve(mdp, fs, settings)
    ws = _Workspace(mdp, fs, settings)
    lam = ws.rows.flatten(res.multipliers)
    theta, eta = res.theta, ws.evaluate(res.theta, lam, RHO)[3]
    radius = Radii(0.2, 0.05, 0.05)
    ws.rescreen(theta, eta, lam, radius)
    assert ws.screen is not None and 0 < ws.screen.rows.size < 0.5 * ws.n_rows
    return ws, theta, eta, lam, radius, rng


def inside(rng: np.random.Generator, radius: Radii, k: int) -> np.ndarray:
    """A random displacement in the ball (on its boundary in one of the norms)."""
    d = rng.normal(size=k)
    d *= min(radius.theta_2 / np.linalg.norm(d), radius.theta_inf / np.abs(d).max())
    return d * rng.uniform(0.5, 1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_screened_rows_stay_inactive_everywhere_in_the_ball(seed):
    ws, theta, eta, lam, radius, rng = screened_workspace(
        SolverSettings(model="constraints"), seed
    )
    out = np.setdiff1d(np.flatnonzero(ws.screenable), ws.screen.rows)
    assert out.size > 0
    for _ in range(20):
        t = theta + inside(rng, radius, theta.size)
        e = eta + rng.uniform(-radius.eta, radius.eta, eta.size)
        h = ws.rows.residual(t, e)
        assert h[out].max() <= 0.0
    # the worst move in the ball for each of the screened rows closest to activity
    h0 = ws.rows.residual(theta, eta)
    for i in out[np.argsort(-h0[out])[:20]]:
        row = ws.rows.take([i]).toarray().ravel()
        d = radius.theta_inf * np.sign(row)
        d *= min(1.0, radius.theta_2 / max(np.linalg.norm(d), 1e-300))
        e = eta.copy()
        if ws.rows.eta_index[i] >= 0:
            e[ws.rows.eta_index[i]] += radius.eta * np.sign(ws.rows.eta_coef[i])
        assert ws.rows.residual(theta + d, e)[i] <= 0.0


@pytest.mark.parametrize("cap", [None, 0.5])
def test_an_evaluation_inside_the_ball_equals_one_over_every_row(cap):
    settings = SolverSettings(model="constraints", multiplier_cap=cap)
    ws, theta, eta, lam, radius, rng = screened_workspace(settings, 3)
    screen = ws.screen
    for _ in range(5):
        t = (
            theta + inside(rng, radius, theta.size) * 0.2
        )  # small enough that eta stays in the ball too
        val, grad, mu, e, smooth, h, used = ws.evaluate(t, lam, RHO)
        assert used is screen
        ws.screen = None
        val_f, grad_f, mu_f, e_f, smooth_f, h_f, used_f = ws.evaluate(t, lam, RHO)
        ws.screen = screen
        assert used_f is None
        # one evaluation over the working rows against every row: the sums differ by rounding only
        assert val == pytest.approx(val_f, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(grad, grad_f, rtol=1e-10, atol=1e-10 * np.abs(grad_f).max())
        np.testing.assert_allclose(mu, mu_f, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(h, h_f[screen.rows], rtol=1e-10, atol=1e-10)
        assert np.count_nonzero(mu_f[np.setdiff1d(np.arange(mu_f.size), screen.rows)]) == 0


def test_leaving_the_ball_evaluates_every_row_and_screens_a_wider_one():
    ws, theta, eta, lam, radius, rng = screened_workspace(SolverSettings(model="constraints"), 4)
    d = rng.normal(size=theta.size)
    far = theta + 3.0 * radius.theta_2 * d / np.linalg.norm(d)
    before = ws.n_full
    out = ws.evaluate(far, lam, RHO)
    assert out[6] is None and out[5].size == ws.n_rows
    assert ws.n_full == before + 1
    assert ws.screen is None or (
        ws.screen.radius.theta_2 >= 2 * 3.0 * radius.theta_2 * (1 - 1e-12)
        and np.allclose(ws.screen.theta_ref, far)
    )


@pytest.mark.parametrize("cap, n_oracle", [(None, 0), (None, 6), (0.1, 0)])
def test_screened_solves_reach_the_unscreened_optimum_cold_and_warm(cap, n_oracle):
    mdp, fs, op, _, edges = feedback(8, 5, 600, 300, n_oracle=n_oracle)
    on = SolverSettings(model="constraints", multiplier_cap=cap)
    off = replace(on, screening=False)
    cold_on, cold_off = solve(mdp, fs, on), solve(mdp, fs, off)
    assert cold_on.success and cold_off.success
    assert cold_on.objective == pytest.approx(cold_off.objective, rel=1e-5)
    np.testing.assert_allclose(
        cold_on.theta, cold_off.theta, atol=1e-3 * np.abs(cold_off.theta).max()
    )
    assert cold_off.n_screened == 0
    fs.extend(op.preferences(12))
    fs.extend(op.star_ratings(6, bin_edges=edges)[0])
    warm_on = solve(mdp, fs, on, state=cold_on.state)
    warm_off = solve(mdp, fs, off, state=cold_off.state)
    assert warm_on.success and warm_off.success
    assert warm_on.n_screened > 0  # the screen did work here, so the equality below is not vacuous
    # summation order differs between the two, and the iterates drift apart within the tolerances (1e-5)
    assert warm_on.objective == pytest.approx(warm_off.objective, rel=1e-5)
    np.testing.assert_allclose(
        warm_on.theta, warm_off.theta, atol=1e-3 * np.abs(warm_off.theta).max()
    )
    assert [c.index for c in warm_on.conflicts] == [c.index for c in warm_off.conflicts]
