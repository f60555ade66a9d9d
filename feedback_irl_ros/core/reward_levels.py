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
maximum-margin level -- is returned, so the result is deterministic.  All
thresholds are solved in one vectorised pass (one sort of all breakpoints).
"""
from __future__ import annotations

import numpy as np

__all__ = ["reward_level_objective", "reward_level_derivative", "minimize_reward_level", "minimize_reward_levels"]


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


def minimize_reward_levels(x: np.ndarray, lam: np.ndarray, s: np.ndarray, group: np.ndarray, upper: np.ndarray,
                           n_groups: int, rho: float, cap: float = np.inf) -> np.ndarray:
    """Exact ``argmin f_j(eta_j)`` for many independent thresholds at once (vectorised).

    Parameters
    ----------
    x, lam, s : (n,) ndarray
        Reward ``phi . theta``, multiplier and row scale of every term.
    group : (n,) int ndarray
        Threshold ``j`` of every term; every threshold needs terms on both sides.
    upper : (n,) bool ndarray
        True for an upper-level item (constraint ``x >= eta``), False for a lower one (``x <= eta``).
    n_groups : int
    rho, cap : float

    Returns
    -------
    (n_groups,) ndarray
        Minimisers; where the minimiser is not unique because every constraint is
        slack with a zero multiplier, the midpoint of that interval.
    """
    finite_cap = bool(np.isfinite(cap))
    w = rho / s ** 2
    lower = ~upper
    # point where mu leaves 0 (upper) / reaches 0 (lower)
    zero_pt = np.where(upper, x - s * lam / rho, x + s * lam / rho)
    # closed form: all lower terms reach 0 before all upper terms leave it -> flat zero interval
    a = np.full(n_groups, -np.inf)
    b = np.full(n_groups, np.inf)
    np.maximum.at(a, group[lower], zero_pt[lower])
    np.minimum.at(b, group[upper], zero_pt[upper])
    eta = 0.5 * (a + b)
    todo = a > b
    if not todo.any():
        return eta
    sel = todo[group]
    g, xs, ls, ss, ws, up = group[sel], x[sel], lam[sel], s[sel], w[sel], upper[sel]
    zp = zero_pt[sel]
    # events: (group, point, slope change); slope of f' is +w on each term's active interval
    pts = [zp]
    dls = [np.where(up, ws, -ws)]
    grp = [g]
    if finite_cap:
        cap_pt = np.where(up, xs + ss * (cap - ls) / rho, xs + ss * (ls - cap) / rho)
        pts.append(cap_pt)
        dls.append(np.where(up, -ws, ws))
        grp.append(g)
    pts_a, dl_a, grp_a = np.concatenate(pts), np.concatenate(dls), np.concatenate(grp)
    order = np.lexsort((pts_a, grp_a))
    pts_a, dl_a, grp_a = pts_a[order], dl_a[order], grp_a[order]
    starts = np.flatnonzero(np.r_[True, grp_a[1:] != grp_a[:-1]])
    ends = np.r_[starts[1:], pts_a.size]
    gid = grp_a[starts]
    # f' at the first event of each group, evaluated directly
    first = np.full(n_groups, np.nan)
    first[gid] = pts_a[starts]
    at = first[g]
    mu = np.clip(ls + rho * np.where(up, at - xs, xs - at) / ss, 0.0, cap)
    d_first = np.bincount(g, weights=np.where(up, mu, -mu) / ss, minlength=n_groups)[gid]
    # slope just left of the first event: lower terms active towards -inf (hard constraints only)
    slope0_all = np.bincount(g, weights=np.where(~up, ws, 0.0), minlength=n_groups) if not finite_cap \
        else np.zeros(n_groups)
    slope0 = slope0_all[gid]
    # slope right of each event, and f' at each event, by segmented cumulative sums
    seg = np.repeat(np.arange(starts.size), ends - starts)
    cum = np.cumsum(dl_a)
    base = np.r_[0.0, cum][starts]
    slope_right = slope0[seg] + cum - base[seg]
    gaps = np.diff(pts_a, append=pts_a[-1])
    gaps[ends - 1] = 0.0
    inc = slope_right * gaps
    cinc = np.cumsum(inc)
    cbase = np.r_[0.0, cinc][starts]
    # f' at each event: f' at the group's first event plus slope x gap of the earlier intervals
    dvals = d_first[seg] + (np.r_[0.0, cinc[:-1]] - cbase[seg])
    nonneg = dvals >= 0
    out = np.empty(starts.size)
    # first index in each group with f' >= 0 (ends-1 sentinel if none)
    idx = np.full(starts.size, -1)
    hit = np.flatnonzero(nonneg)
    if hit.size:
        seg_hit = seg[hit]
        firsts = np.r_[True, seg_hit[1:] != seg_hit[:-1]]
        idx[seg_hit[firsts]] = hit[firsts]
    none = idx < 0
    # root beyond the last event
    last = ends - 1
    sl = slope_right[last]
    out[none] = np.where(sl[none] > 0, pts_a[last][none] - dvals[last][none] / np.where(sl[none] > 0, sl[none], 1.0),
                         pts_a[last][none])
    left = (~none) & (idx == starts)
    out[left] = np.where(slope0[left] > 0, pts_a[idx[left]] - dvals[idx[left]] / np.where(slope0[left] > 0,
                                                                                           slope0[left], 1.0),
                         pts_a[idx[left]])
    mid = (~none) & (idx > starts)
    k = idx[mid]
    sk = slope_right[k - 1]
    root = np.where(sk > 0, pts_a[k - 1] - dvals[k - 1] / np.where(sk > 0, sk, 1.0), pts_a[k])
    out[mid] = np.clip(root, pts_a[k - 1], pts_a[k])
    eta[gid] = out
    return eta


def minimize_reward_level(x_lo: np.ndarray, lam_lo: np.ndarray, s_lo: np.ndarray,
                          x_up: np.ndarray, lam_up: np.ndarray, s_up: np.ndarray,
                          rho: float, cap: float = np.inf) -> float:
    """Exact ``argmin_eta f(eta)`` for one threshold (see :func:`minimize_reward_levels`).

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
    """
    if x_lo.size == 0 or x_up.size == 0:
        raise ValueError("a reward level needs items on both sides")
    n_lo, n_up = x_lo.size, x_up.size
    return float(minimize_reward_levels(
        np.concatenate([x_lo, x_up]), np.concatenate([lam_lo, lam_up]), np.concatenate([s_lo, s_up]),
        np.zeros(n_lo + n_up, dtype=np.int64), np.r_[np.zeros(n_lo, bool), np.ones(n_up, bool)], 1, rho, cap)[0])
