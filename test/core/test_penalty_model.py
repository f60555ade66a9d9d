"""The theta-step's penalty model equals the exact curvature it claims to model, as rows change region.

``PenaltyCurvature`` keeps ``Pi_q = rho (B_q^T B_q - V_q^T V_q)`` and
``(sigma I + Pi_q)^-1`` for the current set ``q`` of rows in the quadratic region
of their penalty: a base factorization (two Woodbury branches: few rows by a
Cholesky in row space, many rows by a direct K x K one) plus a correction for
rows added to or removed from ``q`` since.  Everything is checked against dense
matrices built here from the definition (per reward level, the direction
``sum_i c_i b_i / |c|`` that the nested eta-step removes), and the structured
L-BFGS model against its secant equations.
"""

from __future__ import annotations

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, gridworld, policy_for_reward
from feedback_irl_ros.core.lbfgs import LBFGSMemory
from feedback_irl_ros.core.solvers import SolverSettings
from feedback_irl_ros.core.solvers.constraints.penalty_model import (
    PenaltyCurvature,
    StructuredLBFGS,
)
from feedback_irl_ros.core.solvers.constraints.workspace import Workspace as _Workspace
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

RHO = 30.0
SIGMA = 0.05


def workspace(n_items: int, seed: int) -> tuple[_Workspace, np.random.Generator]:
    rng = np.random.default_rng(seed)
    mdp = gridworld(8)
    true_theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, true_theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(5, policy_for_reward(mdp, true_theta)))
    fb.extend(op.preferences(n_items))
    fb.extend(op.star_ratings(n_items)[0])
    return _Workspace(mdp, fb, SolverSettings(model="constraints")), rng


def dense_curvature(ws: _Workspace, quad: np.ndarray, rho: float) -> np.ndarray:
    rows = np.flatnonzero(quad)
    b = ws.rows.take(rows).toarray()
    hess = b.T @ b
    idx = ws.rows.eta_index[rows]
    for j in np.unique(idx[idx >= 0]):
        sel = idx == j
        c = ws.rows.eta_coef[rows][sel]
        v = c @ b[sel] / np.linalg.norm(c)
        hess -= np.outer(v, v)
    return rho * hess


def quad_at(ws: _Workspace, theta: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    lam = np.where(ws.active, rng.uniform(0, 1, ws.n_rows) * (rng.random(ws.n_rows) < 0.3), 0.0)
    mu = ws.evaluate(theta, lam, RHO)[2]
    return ws.quad_rows(mu)


def assert_exact(
    model: PenaltyCurvature, ws: _Workspace, quad: np.ndarray, rng: np.random.Generator
) -> None:
    pi = dense_curvature(ws, quad, RHO)
    k = pi.shape[0]
    x = rng.normal(size=(k, 3))
    np.testing.assert_allclose(model.times(x), pi @ x, rtol=1e-9, atol=1e-9 * np.abs(pi @ x).max())
    for j in range(3):
        expected = np.linalg.solve(pi + SIGMA * np.eye(k), x[:, j])
        np.testing.assert_allclose(
            model.solve(x[:, j]), expected, rtol=1e-6, atol=1e-8 * np.abs(expected).max()
        )


@pytest.mark.parametrize("n_items, branch", [(4, "woodbury"), (12, "woodbury"), (400, "direct")])
def test_penalty_model_is_exact_for_its_reference_set(n_items, branch):
    ws, rng = workspace(n_items, n_items)
    quad = quad_at(ws, rng.normal(0.0, 20.0, ws.mdp.n_features), rng)
    assert quad.any()
    model = PenaltyCurvature(ws.penalty_rows, quad, RHO, SIGMA)
    assert (quad.sum() <= ws.mdp.n_features) == (branch == "woodbury"), int(quad.sum())
    assert_exact(model, ws, quad, rng)


@pytest.mark.parametrize("n_items", [12, 400])
def test_penalty_model_stays_exact_as_rows_change_region(n_items):
    """Rows added and removed are corrected without refactoring; past max_changes it refactors."""
    ws, rng = workspace(n_items, 100 + n_items)
    theta = rng.normal(0.0, 20.0, ws.mdp.n_features)
    quad = quad_at(ws, theta, rng)
    model = PenaltyCurvature(ws.penalty_rows, quad, RHO, SIGMA, max_changes=12)
    for _step in range(6):
        flip = rng.choice(np.flatnonzero(ws.active), size=int(rng.integers(1, 6)), replace=False)
        quad = quad.copy()
        quad[flip] = ~quad[flip]
        assert model.set_rows(quad)
        assert_exact(model, ws, quad, rng)
    assert not model.set_rows(quad.copy())  # no change, nothing to do
    assert model.factorizations >= 2  # 6 steps of up to 5 flips exceed 12 changes at least once
    # a set far from the reference: refactored, still exact
    other = quad_at(ws, rng.normal(0.0, 20.0, ws.mdp.n_features), rng)
    before = model.factorizations
    model.set_rows(other)
    assert model.factorizations == before + 1
    assert_exact(model, ws, other, rng)


def test_structured_model_satisfies_the_secant_equations():
    """With pairs (s, y) of the smooth part, the model's inverse maps y + Pi s to s (newest pair exactly)."""
    ws, rng = workspace(12, 7)
    quad = quad_at(ws, rng.normal(0.0, 20.0, ws.mdp.n_features), rng)
    k = ws.mdp.n_features
    curvature = PenaltyCurvature(ws.penalty_rows, quad, RHO, SIGMA)
    hidden = rng.normal(size=(k, k))
    hidden = hidden @ hidden.T / k + 0.1 * np.eye(k)  # a stand-in for the MaxEnt Hessian
    memory = LBFGSMemory(5)
    model = StructuredLBFGS(memory, curvature, quad_of=lambda q: q)
    pi = dense_curvature(ws, quad, RHO)
    for _ in range(5):
        s = rng.normal(size=k)
        model.update(s, hidden @ s, quad)
        # BFGS: the newest pair's secant equation holds exactly for the inverse model
        np.testing.assert_allclose(-model.direction(hidden @ s + pi @ s), s, rtol=1e-6, atol=1e-8)
    d = model.direction(rng.normal(size=k))
    assert np.all(np.isfinite(d))
