"""The augmented Lagrangian of the constraints model, minimised over the reward levels exactly.

For fixed multipliers ``lam`` and penalty ``rho`` the theta-step minimises

    A(theta) = min_eta  G(theta) + l2/2 |theta|^2 + sum_i psi(h_i(theta, eta); lam_i)

with ``psi(h; lam) = max_{mu in [lo, C]} mu h - (mu - lam)^2 / (2 rho)``.  The inner
minimisation over ``eta`` (the reward-level update) is exact and runs inside every
evaluation (:func:`eta_step`, :func:`.reward_levels.minimize_reward_levels`); by the
envelope theorem the gradient of ``A`` is the partial gradient at that ``eta``, so
the quasi-Newton theta-step sees a smooth convex function of ``theta`` alone.  Inside
the ball of the workspace's screen only its working rows are evaluated, which is
exact (:mod:`.screening`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ...maxent import maxent_dual
from .reward_levels import minimize_reward_levels
from .screening import Radii, RowScreen

if TYPE_CHECKING:
    from .workspace import Workspace

__all__ = [
    "Evaluation",
    "ThetaExtra",
    "eta_step",
    "eta_step_rows",
    "evaluate",
    "lagrangian_value_grad",
    "psi",
    "theta_objective",
]


class ThetaExtra(NamedTuple):
    """The extra output of the theta-step's objective at a point (:func:`theta_objective`).

    ``quad`` are the rows in the quadratic region of their penalty (the structured
    model's set), the others as in :class:`Evaluation`.
    """

    quad: np.ndarray
    mu: np.ndarray
    eta: np.ndarray
    h: np.ndarray
    screen: RowScreen | None


class Evaluation(NamedTuple):
    """One evaluation of the augmented Lagrangian (:func:`evaluate`).

    ``mu`` has every row; ``h`` has the rows of ``screen`` (every row when it is None).
    """

    value: float
    gradient: np.ndarray
    mu: np.ndarray
    eta: np.ndarray
    smooth_gradient: np.ndarray
    h: np.ndarray
    screen: RowScreen | None


def psi(
    h: np.ndarray, lam: np.ndarray, rho: float, lo: np.ndarray, hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Penalty values and their derivatives ``mu`` (the would-be multipliers)."""
    mu = np.clip(lam + rho * h, lo, hi)
    return mu * h - (mu - lam) ** 2 / (2.0 * rho), mu


def lagrangian_value_grad(
    ws: Workspace, theta: np.ndarray, lam: np.ndarray, rho: float
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Augmented Lagrangian minimised over eta, its theta-gradient, ``mu`` and the optimal eta.

    By the envelope theorem the gradient of ``min_eta A(theta, eta)`` is the
    partial gradient of ``A`` at the exact eta-step, so L-BFGS sees a smooth
    convex function of theta alone.
    """
    val, grad, mu, eta = evaluate(ws, theta, lam, rho)[:4]
    return val, grad, mu, eta


def theta_objective(
    ws: Workspace, lam: np.ndarray, rho: float
) -> Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray, ThetaExtra]]:
    """``x -> (value, gradient, smooth-part gradient, ThetaExtra(quad, mu, eta, h, screen))``."""

    def fun(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, ThetaExtra]:
        val, grad, mu, eta, smooth, h, screen = evaluate(ws, x, lam, rho)
        return val, grad, smooth, ThetaExtra(ws.quad_rows(mu), mu, eta, h, screen)

    return fun


def evaluate(ws: Workspace, theta: np.ndarray, lam: np.ndarray, rho: float) -> Evaluation:
    """:func:`lagrangian_value_grad` plus the smooth part's gradient, ``h`` and the screen used.

    Returns ``(value, gradient, mu, eta, smooth_gradient, h, screen)``: ``mu`` has
    every row; ``h`` has the rows of ``screen`` (every row when it is None).  Inside
    the ball of the workspace's ``screen`` only its working rows are evaluated, which is exact
    (:mod:`.screening`); a point outside it is evaluated over every row and
    screened again.
    """
    ws.n_eval += 1
    g, grad = maxent_dual(ws.mdp, theta, ws.phi_hat)
    val = g + 0.5 * ws.l2 * float(theta @ theta)
    grad = grad + ws.l2 * theta
    smooth = grad
    m = ws.rows.n_rows
    if not m:
        return Evaluation(val, grad, np.zeros(0), np.zeros(0), smooth, np.zeros(0), None)
    screen = ws.screen
    if screen is not None and screen.holds_theta(theta):
        a_w = screen.a @ theta
        eta = eta_step_rows(ws, screen, a_w, lam, rho)
        if screen.holds_eta(eta):
            h = a_w - screen.c
            if screen.eta_pos.size:
                h[screen.eta_pos] += screen.eta_coef * eta[screen.eta_group]
            pen, mu_w = psi(h, lam[screen.rows], rho, screen.lo, ws.cap)
            mu = np.zeros(m)
            mu[screen.rows] = mu_w
            return Evaluation(
                val + float(pen.sum()), grad + screen.a_t @ mu_w, mu, eta, smooth, h, screen
            )
    ws.n_full += 1
    a_theta = ws.a_times(theta)
    eta = eta_step(ws, theta, lam, rho)
    h = ws.residual(a_theta, eta)
    pen, mu = psi(h, lam, rho, ws.lo, ws.cap)
    mu[ws.inactive_rows] = 0.0
    pen[ws.inactive_rows] = 0.0
    if screen is not None:  # left the ball: a wider one around this point
        moved = Radii.of_motion(theta - screen.theta_ref, eta - screen.eta_ref, factor=1.0)
        ws.rescreen(theta, eta, lam, moved.widened(screen.radius).scaled(2.0), h=h)
    return Evaluation(val + float(pen.sum()), grad + ws.at_times(mu), mu, eta, smooth, h, None)


def eta_step_rows(
    ws: Workspace, screen: RowScreen, a_w: np.ndarray, lam: np.ndarray, rho: float
) -> np.ndarray:
    """The exact eta-step from the working rows of ``screen`` (``a_w`` = their ``A @ theta``)."""
    n_levels = ws.rows.n_thresholds
    if not n_levels:
        return np.zeros(0)
    # star reward of the row's item: the under rows hold phi / s (coefficient -1/s), the over rows -phi / s
    x = -a_w[screen.eta_pos] / screen.eta_coef
    return _warm_reward_levels(ws, screen, x, lam[screen.rows[screen.eta_pos]], n_levels, rho)


def eta_step(ws: Workspace, theta: np.ndarray, lam: np.ndarray, rho: float) -> np.ndarray:
    """Exact minimiser over all reward levels (:func:`.reward_levels.minimize_reward_levels`).

    The star rewards come from the workspace's cached product ``A theta``.
    """
    n_levels = ws.rows.n_thresholds
    if not n_levels:
        return np.zeros(0)
    x = ws.full_products(theta)[1][ws.rows.eta_item]  # star reward x = phi . theta of every term
    return _warm_reward_levels(ws, ws, x, lam[ws.eta_rows], n_levels, rho)


def _warm_reward_levels(
    ws: Workspace,
    terms: RowScreen | Workspace,
    x: np.ndarray,
    lam_terms: np.ndarray,
    n_levels: int,
    rho: float,
) -> np.ndarray:
    """The exact reward levels of ``terms``' star terms, started from and stored in ``ws.eta_last``.

    The previous levels are a good start: consecutive calls differ by one small step of theta.

    Parameters
    ----------
    ws : Workspace
        Holds the multiplier cap and the previous levels.
    terms : RowScreen or Workspace
        The star terms (``eta_scale``, ``eta_group``, ``eta_upper``, ``eta_index``): a
        screen's working rows or all of the workspace's.
    x, lam_terms : (e,) ndarray
        Star reward and multiplier of each term.
    n_levels : int
    rho : float

    Returns
    -------
    (n_levels,) ndarray
    """
    eta = minimize_reward_levels(
        x,
        lam_terms,
        terms.eta_scale,
        terms.eta_group,
        terms.eta_upper,
        n_levels,
        rho,
        ws.cap,
        start=ws.eta_last,
        index=terms.eta_index,
    )
    ws.eta_last = eta
    return eta
