"""Exact minimiser of the augmented Lagrangian over one star-rating reward level.

The paper's closed-form expression for the reward levels ``eta`` is garbled in
print; this module derives and solves the step exactly.

For the threshold ``eta`` between two consecutive non-empty rating levels, the
items of the lower level carry the constraints ``h = (x_i - eta) / s_i <= 0``
and the items of the upper level ``h = (eta - x_j) / s_j <= 0``, where
``x = Phi theta`` are their rewards and ``s`` their row scales.  Each
constraint enters the augmented Lagrangian through

    psi(h; lam) = max_{mu in [0, C]}  mu h - (mu - lam)^2 / (2 rho),

whose derivative is ``mu(h) = clip(lam + rho h, 0, C)`` (the classic
Powell-Hestenes-Rockafellar term when ``C = inf``; with a finite multiplier cap
it grows linearly, which is exactly the L1 penalty).  So the 1-D objective
``f(eta)`` is a convex piecewise quadratic/linear function with derivative

    f'(eta) = sum_upper mu_j(eta) / s_j  -  sum_lower mu_i(eta) / s_i,

which is monotone, piecewise linear, with breakpoints where each ``mu`` leaves
0 or reaches ``C``.  We sort the breakpoints, accumulate the slope, locate the
zero crossing and return it; where ``f'`` is zero on a whole interval (every
constraint slack with zero multiplier), the midpoint of that interval -- the
maximum-margin level -- is returned, so the result is deterministic.
"""
from __future__ import annotations

import numpy as np

__all__ = ["reward_level_objective", "reward_level_derivative", "minimize_reward_level"]


def _terms(eta: float, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap):
    mu_lo = np.clip(lam_lo + rho * (x_lo - eta) / s_lo, 0.0, cap)
    mu_up = np.clip(lam_up + rho * (eta - x_up) / s_up, 0.0, cap)
    return mu_lo, mu_up


def reward_level_objective(eta: float, x_lo: np.ndarray, lam_lo: np.ndarray, s_lo: np.ndarray,
                           x_up: np.ndarray, lam_up: np.ndarray, s_up: np.ndarray,
                           rho: float, cap: float = np.inf) -> float:
    """``f(eta)``: the augmented-Lagrangian terms that depend on one reward level."""
    h_lo = (x_lo - eta) / s_lo
    h_up = (eta - x_up) / s_up
    mu_lo, mu_up = _terms(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    return float(np.sum(mu_lo * h_lo - (mu_lo - lam_lo) ** 2 / (2 * rho))
                 + np.sum(mu_up * h_up - (mu_up - lam_up) ** 2 / (2 * rho)))


def reward_level_derivative(eta: float, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap=np.inf) -> float:
    """``f'(eta)``."""
    mu_lo, mu_up = _terms(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    return float(np.sum(mu_up / s_up) - np.sum(mu_lo / s_lo))


def minimize_reward_level(x_lo: np.ndarray, lam_lo: np.ndarray, s_lo: np.ndarray,
                          x_up: np.ndarray, lam_up: np.ndarray, s_up: np.ndarray,
                          rho: float, cap: float = np.inf) -> float:
    """Exact ``argmin_eta f(eta)`` for one threshold.

    Parameters
    ----------
    x_lo, lam_lo, s_lo : (n_lo,) ndarray
        Rewards, multipliers (of ``x <= eta``) and row scales of the lower level's items.
    x_up, lam_up, s_up : (n_up,) ndarray
        Rewards, multipliers (of ``x >= eta``) and row scales of the upper level's items.
    rho : float
        Penalty parameter (> 0).
    cap : float
        Multiplier cap ``C`` (``inf`` for hard constraints).

    Returns
    -------
    float
        A minimiser; the midpoint of the minimising interval when it is not unique.
    """
    if x_lo.size == 0 or x_up.size == 0:
        raise ValueError("a reward level needs items on both sides")
    finite_cap = np.isfinite(cap)
    # Each term mu/s * (+-1) is linear with slope rho/s^2 on its active interval.
    w_lo = rho / s_lo ** 2
    w_up = rho / s_up ** 2
    # lower item: inner = lam + rho (x - eta)/s, active for eta in [x + s (lam - C)/rho, x + s lam/rho]
    lo_end = x_lo + s_lo * lam_lo / rho          # mu reaches 0 here (and stays 0 to the right)
    up_start = x_up - s_up * lam_up / rho        # mu leaves 0 here
    # Closed form when the lower items all reach 0 before the upper items leave 0: a flat zero interval.
    a, b = float(lo_end.max()), float(up_start.min())
    if a <= b:
        return 0.5 * (a + b)
    points = [lo_end, up_start]
    deltas = [-w_lo, w_up]
    slope0 = 0.0 if finite_cap else float(w_lo.sum())
    if finite_cap:
        lo_start = x_lo + s_lo * (lam_lo - cap) / rho
        up_end = x_up + s_up * (cap - lam_up) / rho
        points += [lo_start, up_end]
        deltas += [w_lo, -w_up]
    pts = np.concatenate(points)
    dl = np.concatenate(deltas)
    order = np.argsort(pts, kind="stable")
    pts, dl = pts[order], dl[order]
    d0 = reward_level_derivative(float(pts[0]), x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    # slope on the interval just right of each breakpoint
    slopes = slope0 + np.cumsum(dl)
    # derivative at each breakpoint via accumulated slope * gap
    gaps = np.diff(pts)
    dvals = np.empty(pts.size)
    dvals[0] = d0
    if pts.size > 1:
        dvals[1:] = d0 + np.cumsum(slopes[:-1] * gaps)
    idx = int(np.searchsorted(dvals, 0.0, side="left"))  # first breakpoint with f' >= 0
    if idx == 0:
        if slope0 <= 0:
            return float(pts[0])
        eta = float(pts[0]) - d0 / slope0
    elif idx >= pts.size:
        slope_end = float(slopes[-1])
        if slope_end <= 0:
            return float(pts[-1])
        eta = float(pts[-1]) - dvals[-1] / slope_end
    else:
        # root in [pts[idx-1], pts[idx]]; check for a flat zero interval to the right
        s = float(slopes[idx - 1])
        eta = float(pts[idx]) if s <= 0 else float(pts[idx - 1]) - dvals[idx - 1] / s
        eta = min(max(eta, float(pts[idx - 1])), float(pts[idx]))
        jdx = int(np.searchsorted(dvals, 0.0, side="right"))  # first breakpoint with f' > 0
        if jdx > idx and dvals[idx] == 0.0:
            right = float(pts[jdx - 1])
            if jdx < pts.size and slopes[jdx - 1] > 0:
                right = float(pts[jdx - 1])
            eta = 0.5 * (eta + right)
            return eta
    # polish: one exact Newton step on the linear piece containing eta
    d = reward_level_derivative(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    mu_lo, mu_up = _terms(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    active = float(np.sum(w_lo[(mu_lo > 0) & (mu_lo < cap)]) + np.sum(w_up[(mu_up > 0) & (mu_up < cap)]))
    if active > 0 and d != 0.0:
        cand = eta - d / active
        if abs(reward_level_derivative(cand, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)) < abs(d):
            eta = cand
    return eta
