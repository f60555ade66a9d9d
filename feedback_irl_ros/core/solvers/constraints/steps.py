"""The steps of one outer ADMM iteration of the constraints model.

1. :func:`screen_for_iteration`: the rows that can carry a penalty in a ball
   twice as wide as the last outer iteration moved (:mod:`.screening`);
2. :func:`theta_step`: the x-update, a quasi-Newton minimisation of the augmented
   Lagrangian with the reward levels minimised exactly inside every evaluation
   (:mod:`.lagrangian`), its line search started by :func:`step_length_model`;
3. :func:`multiplier_update`: ``lam <- clip(lam + rho h, lo, C)`` and the KKT residuals
   with the scales of their relative tolerances;
4. :func:`infeasible` and :func:`adapt_rho`: infeasibility detection and residual
   balancing of ``rho``.

The loop that strings them together, with its deadline and callback, is
:meth:`.solve.ConstraintSolver._advance`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ...lbfgs import LBFGSMemory, LBFGSOutcome, minimize_lbfgs, minimize_quasi_newton
from ..types import SolverSettings
from .lagrangian import lagrangian_value_grad, theta_objective
from .penalty_model import PenaltyCurvature, StructuredLBFGS
from .run import Iteration, Run
from .screening import Radii
from .workspace import Workspace

__all__ = [
    "MultiplierUpdate",
    "adapt_rho",
    "infeasible",
    "multiplier_update",
    "screen_for_iteration",
    "step_length_model",
    "theta_step",
]

#: First screening radius of a warm start, relative to ``|theta|_inf`` (the ball widens whenever an
#: iterate leaves it).
WARM_RADIUS = 1e-3


def step_length_model(
    ws: Workspace, lam: np.ndarray, rho: float
) -> Callable[[np.ndarray, np.ndarray, np.ndarray, tuple], float]:
    """First trial step of the theta-step's line search, from a 1-D model along the direction.

    Along ``theta + t d`` the model is the smooth part's quadratic model plus the
    *exact* piecewise-quadratic penalty, each row's residual moving by
    ``t (a_i . d + c_i eps_j)`` where ``eps_j`` is the reward level's optimal
    linear response (what the nested eta-step does within the current rows).
    Without kinks in ``(0, 1]`` the model's minimiser is the unit Newton step;
    rows that enter their quadratic region (curvature ``rho`` each) or leave it
    move it, which the true line search would otherwise find by backtracking
    one full evaluation at a time.
    """
    active_eta = ws.eta_rows
    coef = ws.eta_coef_rows
    n_levels = ws.rows.n_thresholds

    def first_step(d: np.ndarray, g: np.ndarray, g_smooth: np.ndarray, extra: tuple) -> float:
        quad, _, _, h, screen = extra
        if screen is None:  # every row
            delta = ws.rows.products(d)[0]
            delta[ws.inactive_rows] = 0.0
            lam_r, lo_r, eta_at, eta_group, eta_coef = (
                lam,
                ws.lo,
                active_eta,
                ws.eta_group,
                coef,
            )
        else:  # the working rows of the evaluation's ball; the others stay inactive along the step
            delta = screen.a @ d
            lam_r, lo_r, quad = lam[screen.rows], screen.lo, quad[screen.rows]
            eta_at, eta_group, eta_coef = screen.eta_pos, screen.eta_group, screen.eta_coef
        if eta_at.size and n_levels:
            in_q = quad[eta_at]
            num = np.bincount(
                eta_group,
                weights=np.where(in_q, eta_coef * delta[eta_at], 0.0),
                minlength=n_levels,
            )
            den = np.bincount(
                eta_group, weights=np.where(in_q, eta_coef * eta_coef, 0.0), minlength=n_levels
            )
            eps = np.where(den > 0, -num / np.where(den > 0, den, 1.0), 0.0)
            delta[eta_at] += eta_coef * eps[eta_group]
        slope = float(g @ d)
        if not slope < 0:
            return 1.0
        # the model's total curvature along d is -g.d (Newton); the smooth part's is that minus the penalty's
        curv_pen = rho * float(np.sum(np.where(quad, delta * delta, 0.0)))
        c_smooth = max(-slope - curv_pen, 0.0)
        g_s = float(g_smooth @ d)
        base = lam_r + rho * h
        step_d = rho * delta

        def dphi(t: float) -> tuple[float, float]:
            inner = base + t * step_d
            mu = np.clip(inner, lo_r, ws.cap)
            inside = (inner > lo_r) & (inner < ws.cap)
            return (
                g_s + t * c_smooth + float(delta @ mu),
                c_smooth + rho * float(np.sum(np.where(inside, delta * delta, 0.0))),
            )

        lo_t, hi_t = 0.0, 1.0
        value, curvature = dphi(1.0)
        if value <= 0:
            return 1.0
        t = 1.0
        for _ in range(12):  # safeguarded Newton on the monotone piecewise-linear phi'
            hi_t = t if value > 0 else hi_t
            lo_t = t if value < 0 else lo_t
            t_new = t - value / curvature if curvature > 0 else 0.5 * (lo_t + hi_t)
            t = t_new if lo_t < t_new < hi_t else 0.5 * (lo_t + hi_t)
            value, curvature = dphi(t)
            if abs(value) <= 1e-9 * abs(slope):
                break
        return float(min(max(t, 1e-3), 1.0))

    return first_step


def screen_for_iteration(ws: Workspace, run: Run) -> None:
    """Screen the rows for a ball twice as wide as the last outer iteration moved.

    A warm start's first iteration screens a small ball (:data:`WARM_RADIUS`); a cold
    start moves too far to screen.
    """
    size = max(1.0, float(np.abs(run.theta).max(initial=0.0)))
    radius: Radii | None
    if run.theta_before is not None and run.eta_before is not None:
        radius = Radii.of_motion(
            run.theta - run.theta_before,
            run.eta - run.eta_before,
            floor=1e-9 * size,
        )
    elif run.warm:
        radius = Radii(WARM_RADIUS * size, WARM_RADIUS * size, WARM_RADIUS * size)
    else:
        radius = None
    ws.rescreen(run.theta, run.eta, run.lam, radius)


def theta_step(
    ws: Workspace,
    it: Iteration,
    theta: np.ndarray,
    lam: np.ndarray,
    rho: float,
    memory: LBFGSMemory,
    settings: SolverSettings,
    deadline_passed: Callable[[], bool],
) -> LBFGSOutcome:
    """The x-update: minimise the augmented Lagrangian in ``theta`` from ``theta`` (eta nested, exact).

    With ``settings.precondition`` the model is the penalty's exact curvature, kept
    current as rows change region, plus L-BFGS pairs of the MaxEnt part only
    (:class:`.penalty_model.StructuredLBFGS`, built once per outer iteration and kept in
    ``it``); otherwise plain L-BFGS on the whole objective.  The step continues
    ``it`` (its inner iterations so far, its last evaluation) and stops at
    ``it.gtol``, after ``settings.inner_iterations`` in all, or at the deadline.
    """
    remaining = max(settings.inner_iterations - it.inner_done, 0)
    if settings.precondition and ws.n_rows:
        # exact penalty curvature, kept current as rows change region; L-BFGS only for G
        fun = theta_objective(ws, lam, rho)
        start = fun(theta) if it.current is None else it.current
        if it.model is None:
            sigma = 1.0 / memory.gamma() if memory.pairs else max(ws.l2, 1e-3)
            it.model = StructuredLBFGS(
                memory,
                PenaltyCurvature(ws.penalty_rows, start[3][0], rho, sigma),
                quad_of=lambda extra: extra[0],
            )
        return minimize_quasi_newton(
            fun,
            theta,
            it.model,
            gtol=it.gtol,
            max_iterations=remaining,
            f0=start,
            should_stop=deadline_passed,
            first_step=step_length_model(ws, lam, rho),
        )
    return minimize_lbfgs(
        lambda x: lagrangian_value_grad(ws, x, lam, rho)[:2],
        theta,
        memory,
        gtol=it.gtol,
        max_iterations=remaining,
        f0=None if it.current is None else it.current[:2],
        should_stop=deadline_passed,
    )


@dataclass(frozen=True)
class MultiplierUpdate:
    """The new multipliers and the KKT residuals of one outer iteration (:func:`multiplier_update`).

    Attributes
    ----------
    lam : ndarray
        ``clip(lam + rho h, lo, C)`` at the new point, one per row id.
    r_prim : float
        Primal residual ``|(lam_new - lam) / rho|_inf``.
    r_dual : float
        Dual residual ``|grad G + l2 theta + A^T lam_new|_inf``.
    prim_scale, dual_scale : float
        Magnitudes of the terms that must balance: the relative tolerances scale with them.
    """

    lam: np.ndarray
    r_prim: float
    r_dual: float
    prim_scale: float
    dual_scale: float


def multiplier_update(
    ws: Workspace,
    theta: np.ndarray,
    lam: np.ndarray,
    rho: float,
    mu: np.ndarray,
    grad_al: np.ndarray,
) -> MultiplierUpdate:
    """The multiplier update at the theta-step's end point, and the KKT residuals.

    ``lam + rho g+ == clip(lam + rho h, lo, C) == mu`` at the new point, so the new
    multipliers are that evaluation's ``mu``; ``grad_al`` is its gradient.
    """
    n_rows = ws.n_rows
    lam_new = mu
    r_prim = float(np.abs(lam_new - lam).max(initial=0.0)) / rho if n_rows else 0.0
    r_dual = float(np.abs(grad_al).max(initial=0.0))
    # relative tolerances scale with the magnitudes of the terms that must balance
    # (as OSQP does), not with the residuals themselves, which vanish at the optimum
    atl = ws.at_times(lam_new) if n_rows else np.zeros_like(theta)
    phi_tilde = grad_al - atl - ws.l2 * theta + ws.phi_hat
    dual_scale = max(
        float(np.abs(phi_tilde).max(initial=0.0)),
        float(np.abs(ws.phi_hat).max(initial=0.0)),
        float(np.abs(ws.l2 * theta).max(initial=0.0)),
        float(np.abs(atl).max(initial=0.0)),
    )
    if n_rows:
        ah = ws.a_times(theta)
        prim_scale = max(
            float(np.abs(ah[ws.active]).max(initial=0.0)),
            float(np.abs(ws.rows.c).max(initial=0.0)),
            1.0,
        )
    else:
        prim_scale = 1.0
    return MultiplierUpdate(lam_new, r_prim, r_dual, prim_scale, dual_scale)


def infeasible(
    run: Run, settings: SolverSettings, iterations: int, solved: bool, n_rows: int
) -> bool:
    """Record this iteration's primal residual; True when the hard constraints look infeasible.

    Infeasible: the residual has stalled although ``rho`` is at its maximum and every
    theta-step of the window was solved (``solved``: this one reached its tolerance; a
    residual that stalls because the theta-steps were cut short says nothing about the
    constraints), or a multiplier beyond ``1e12``.  Only hard constraints (no multiplier
    cap) can be infeasible.
    """
    history = run.history
    history.append(run.r_prim)
    if not solved:
        run.unsolved_at = iterations
    if settings.multiplier_cap is None and n_rows:
        if run.rho >= settings.rho_max * (1 - 1e-12):
            run.rho_max_since = iterations if run.rho_max_since is None else run.rho_max_since
            w = settings.stall_iterations
            if (
                iterations - max(run.rho_max_since, run.unsolved_at) >= w
                and len(history) > w
                and history[-1] >= 0.99 * history[-1 - w]
            ):
                return True
        if float(np.abs(run.lam).max(initial=0.0)) > 1e12:
            return True
    return False


def adapt_rho(run: Run, settings: SolverSettings) -> None:
    """Residual balancing of ``rho`` on the normalized residuals of the iteration just done.

    Plus the classic augmented-Lagrangian rule: grow ``rho`` while the primal residual
    fails to halve (the preconditioned theta-step keeps the larger ``rho`` cheap); shrink
    it when the dual residual lags far behind.
    """
    rho, history = run.rho, run.history
    d_norm = run.r_dual / run.dual_tol
    stalled = len(history) > 1 and run.r_prim > 0.5 * history[-2] and run.r_prim_norm > 1.0
    if run.r_prim_norm > settings.balance_ratio * max(d_norm, 1.0) or stalled:
        run.rho = float(min(rho * settings.rho_growth, settings.rho_max))
    elif d_norm > settings.balance_ratio * max(run.r_prim_norm, 1.0):
        run.rho = float(max(rho / settings.rho_growth, settings.rho_min))
