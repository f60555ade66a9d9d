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

from dataclasses import dataclass

import numpy as np

from ...buffers import GrowableArray

__all__ = [
    "AppendableGroupIndex",
    "GroupIndex",
    "minimize_reward_level",
    "minimize_reward_levels",
    "reward_level_derivative",
    "reward_level_objective",
]


def _terms(eta: float, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap):
    mu_lo = np.clip(lam_lo + rho * (x_lo - eta) / s_lo, 0.0, cap)
    mu_up = np.clip(lam_up + rho * (eta - x_up) / s_up, 0.0, cap)
    return mu_lo, mu_up


def reward_level_objective(
    eta: float,
    x_lo: np.ndarray,
    lam_lo: np.ndarray,
    s_lo: np.ndarray,
    x_up: np.ndarray,
    lam_up: np.ndarray,
    s_up: np.ndarray,
    rho: float,
    cap: float = np.inf,
) -> float:
    """``f(eta)``: the augmented-Lagrangian terms that depend on one reward level."""
    h_lo = (x_lo - eta) / s_lo
    h_up = (eta - x_up) / s_up
    mu_lo, mu_up = _terms(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    return float(
        np.sum(mu_lo * h_lo - (mu_lo - lam_lo) ** 2 / (2 * rho))
        + np.sum(mu_up * h_up - (mu_up - lam_up) ** 2 / (2 * rho))
    )


def reward_level_derivative(
    eta: float, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap=np.inf
) -> float:
    """``f'(eta)``."""
    mu_lo, mu_up = _terms(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    return float(np.sum(mu_up / s_up) - np.sum(mu_lo / s_lo))


def _group_sort(points: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """Permutation ordering by group, then by point (``np.lexsort((points, groups))``, faster).

    A quicksort of the points followed by a stable sort of the groups: numpy's
    stable sort of 16-bit integers is a radix sort, five times faster than
    ``lexsort`` on the 20,000 events of 10,000 star ratings.
    """
    if n_groups > np.iinfo(np.int16).max:
        return np.lexsort((points, groups))
    by_point = np.argsort(points)
    return by_point[np.argsort(groups[by_point].astype(np.int16), kind="stable")]


@dataclass(frozen=True)
class GroupIndex:
    """The terms ordered by threshold, for per-threshold reductions (build once with :meth:`of`)."""

    order: np.ndarray
    groups: np.ndarray
    starts: np.ndarray

    @classmethod
    def of(cls, groups: np.ndarray, n_groups: int) -> GroupIndex:
        """Index of ``groups`` (threshold of every term)."""
        key = groups.astype(np.int16) if n_groups <= np.iinfo(np.int16).max else groups
        order = np.argsort(key, kind="stable")
        sorted_groups = groups[order]
        starts = (
            np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
            if groups.size
            else np.zeros(0, dtype=np.int64)
        )
        return cls(order, sorted_groups[starts], starts)

    def reduce(
        self, values: np.ndarray, n_groups: int, ufunc: np.ufunc, empty: float
    ) -> np.ndarray:
        """``ufunc.reduce`` of ``values`` per threshold (``empty`` for thresholds without terms)."""
        out = np.full(n_groups, empty)
        if values.size:
            out[self.groups] = ufunc.reduceat(values[self.order], self.starts)
        return out


class AppendableGroupIndex:
    """A :class:`GroupIndex` of terms appended over time: a sorted base plus an unsorted tail.

    :meth:`reduce` equals ``GroupIndex.of(groups, n_groups).reduce(...)`` of all terms
    for order-free reductions (``np.maximum``, ``np.minimum``, the only ones the
    eta-step uses): the base is reduced by segments, the tail folded in with
    ``ufunc.at``.  The tail is merged into the base once it holds more than
    ``1/16`` of the terms, so an append costs its own terms plus, amortised, 16
    moved entries per term, never a sort of every stored term.

    Parameters
    ----------
    n_groups : int
        Number of thresholds.
    """

    _MIN_TAIL = 4096

    def __init__(self, n_groups: int) -> None:
        self.n_groups = int(n_groups)
        self._groups = GrowableArray(np.int64)
        self._base = GroupIndex.of(np.zeros(0, dtype=np.int64), self.n_groups)
        self._n_base = 0
        self.moved = 0  # entries re-sorted by merges

    def __len__(self) -> int:
        return len(self._groups)

    def reset(self, groups: np.ndarray, n_groups: int) -> None:
        """Index ``groups`` from scratch (e.g. after the thresholds were renumbered)."""
        self.n_groups = int(n_groups)
        self._groups.clear()
        self._groups.extend(np.asarray(groups, dtype=np.int64))
        self._merge()

    def extend(self, groups: np.ndarray) -> None:
        """Append the thresholds of new terms (they follow every earlier term)."""
        self._groups.extend(np.asarray(groups, dtype=np.int64))
        if len(self._groups) - self._n_base > max(self._MIN_TAIL, self._n_base // 16):
            self._merge()

    def _merge(self) -> None:
        self._base = GroupIndex.of(self._groups.view, self.n_groups)
        self._n_base = len(self._groups)
        self.moved += self._n_base

    def reduce(
        self, values: np.ndarray, n_groups: int, ufunc: np.ufunc, empty: float
    ) -> np.ndarray:
        """``ufunc.reduce`` of ``values`` (one per term, in term order) per threshold."""
        nb = self._n_base
        out = (
            self._base.reduce(values[:nb], n_groups, ufunc, empty)
            if nb
            else np.full(n_groups, empty)
        )
        if values.size > nb:
            ufunc.at(out, self._groups.view[nb : values.size], values[nb:])
        return out


def _newton_levels(
    x, lam, s, w, group, upper, n_groups, rho, cap, start, lo, hi, todo, max_steps: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Bracketed Newton on the piecewise-linear ``f'`` of every threshold; returns (settled, eta).

    ``f'`` is linear between breakpoints, so a Newton step taken inside the
    root's piece lands on the root up to rounding; steps that would leave the
    bracket ``[lo, hi]`` bisect instead.  A threshold is settled when ``|f'|`` is
    at rounding level relative to the sum of its terms.
    """
    sign = np.where(upper, 1.0, -1.0)
    inv_s = 1.0 / s
    lo, hi = lo.copy(), hi.copy()
    eta = np.where(todo, np.clip(np.nan_to_num(start, nan=0.0), lo, hi), 0.0)
    eta = np.where(todo & ~np.isfinite(eta), 0.5 * (lo + hi), eta)
    settled = np.zeros(n_groups, dtype=bool)
    for _ in range(max_steps):
        t = lam + (rho * sign) * (eta[group] - x) * inv_s
        mu = np.clip(t, 0.0, cap)
        d = np.bincount(group, weights=sign * mu * inv_s, minlength=n_groups)
        scale = np.bincount(group, weights=mu * inv_s, minlength=n_groups)
        settled = todo & (np.abs(d) <= 1e-13 * scale)
        if settled.sum() == todo.sum():
            break
        slope = np.bincount(
            group, weights=np.where((t > 0) & (t < cap), w, 0.0), minlength=n_groups
        )
        lo = np.where(d < 0, eta, lo)
        hi = np.where(d > 0, eta, hi)
        newton = eta - d / np.where(slope > 0, slope, 1.0)
        ok = (slope > 0) & (newton > lo) & (newton < hi)
        eta = np.where(settled | ~todo, eta, np.where(ok, newton, 0.5 * (lo + hi)))
    return settled, eta


def minimize_reward_levels(
    x: np.ndarray,
    lam: np.ndarray,
    s: np.ndarray,
    group: np.ndarray,
    upper: np.ndarray,
    n_groups: int,
    rho: float,
    cap: float = np.inf,
    start: np.ndarray | None = None,
    index: GroupIndex | AppendableGroupIndex | None = None,
) -> np.ndarray:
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
    start : (n_groups,) ndarray, optional
        A guess (e.g. the previous solution when ``x`` changed a little): the
        thresholds are then first sought by bracketed Newton steps on ``f'``, which
        land on the exact root as soon as they reach its linear piece; thresholds
        not settled after a few steps go through the exact breakpoint sort.
    index : GroupIndex or AppendableGroupIndex, optional
        ``GroupIndex.of(group, n_groups)``, when the caller solves the same
        structure many times.

    Returns
    -------
    (n_groups,) ndarray
        Minimisers; where the minimiser is not unique because every constraint is
        slack with a zero multiplier, the midpoint of that interval.

    Notes
    -----
    For a threshold without a flat zero interval, ``f'(b) < 0 < f'(a)`` at
    ``b = min`` of the upper terms' zero points and ``a = max`` of the lower
    terms' ones, so ``[b, a]`` brackets the root.
    """
    finite_cap = bool(np.isfinite(cap))
    w = rho / s**2
    lower = ~upper
    # point where mu leaves 0 (upper) / reaches 0 (lower)
    zero_pt = np.where(upper, x - s * lam / rho, x + s * lam / rho)
    # closed form: all lower terms reach 0 before all upper terms leave it -> flat zero interval
    index = index if index is not None else GroupIndex.of(group, n_groups)
    a = index.reduce(np.where(lower, zero_pt, -np.inf), n_groups, np.maximum, -np.inf)
    b = index.reduce(np.where(upper, zero_pt, np.inf), n_groups, np.minimum, np.inf)
    eta = 0.5 * (a + b)
    todo = a > b
    if not todo.any():
        return eta
    if start is not None:
        settled, value = _newton_levels(
            x, lam, s, w, group, upper, n_groups, rho, cap, start, b, a, todo
        )
        eta[settled] = value[settled]
        todo &= ~settled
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
    order = _group_sort(pts_a, grp_a, n_groups)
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
    slope0_all = (
        np.bincount(g, weights=np.where(~up, ws, 0.0), minlength=n_groups)
        if not finite_cap
        else np.zeros(n_groups)
    )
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
    out[none] = np.where(
        sl[none] > 0,
        pts_a[last][none] - dvals[last][none] / np.where(sl[none] > 0, sl[none], 1.0),
        pts_a[last][none],
    )
    left = (~none) & (idx == starts)
    out[left] = np.where(
        slope0[left] > 0,
        pts_a[idx[left]] - dvals[idx[left]] / np.where(slope0[left] > 0, slope0[left], 1.0),
        pts_a[idx[left]],
    )
    mid = (~none) & (idx > starts)
    k = idx[mid]
    sk = slope_right[k - 1]
    root = np.where(sk > 0, pts_a[k - 1] - dvals[k - 1] / np.where(sk > 0, sk, 1.0), pts_a[k])
    out[mid] = np.clip(root, pts_a[k - 1], pts_a[k])
    eta[gid] = out
    return eta


def minimize_reward_level(
    x_lo: np.ndarray,
    lam_lo: np.ndarray,
    s_lo: np.ndarray,
    x_up: np.ndarray,
    lam_up: np.ndarray,
    s_up: np.ndarray,
    rho: float,
    cap: float = np.inf,
) -> float:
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
    return float(
        minimize_reward_levels(
            np.concatenate([x_lo, x_up]),
            np.concatenate([lam_lo, lam_up]),
            np.concatenate([s_lo, s_up]),
            np.zeros(n_lo + n_up, dtype=np.int64),
            np.r_[np.zeros(n_lo, bool), np.ones(n_up, bool)],
            1,
            rho,
            cap,
        )[0]
    )
