"""The exact eta-step against brute-force 1-D minimisation of the augmented Lagrangian term."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from feedback_irl_ros.core.solvers.constraints.reward_levels import (
    minimize_reward_level,
    minimize_reward_levels,
    reward_level_derivative,
    reward_level_objective,
)


def independent_objective(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap):
    """``f(eta)`` written from the definition psi(h) = max_{mu in [0, C]} mu h - (mu - lam)^2 / (2 rho).

    ``eta`` may be a scalar or a 1-D array (vectorised over the grid).
    """
    e = np.asarray(eta, dtype=float)[..., None]

    def psi(h, lam):
        mu = np.clip(lam + rho * h, 0.0, cap)  # the maximiser of a concave quadratic on [0, C]
        return mu * h - (mu - lam) ** 2 / (2 * rho)

    out = psi((x_lo - e) / s_lo, lam_lo).sum(axis=-1) + psi((e - x_up) / s_up, lam_up).sum(axis=-1)
    return float(out) if out.ndim == 0 else out


def breakpoints(x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap):
    pts = [x_lo + s_lo * lam_lo / rho, x_up - s_up * lam_up / rho]
    if np.isfinite(cap):
        pts += [x_lo + s_lo * (lam_lo - cap) / rho, x_up + s_up * (cap - lam_up) / rho]
    return np.concatenate(pts)


def brute_force_min(args) -> tuple[float, float]:
    """Dense grid over the breakpoint range, then bounded Brent refinement around the best point."""
    pts = breakpoints(*args)
    lo, hi = float(pts.min()), float(pts.max())
    width = max(hi - lo, 1e-6)
    grid = np.linspace(lo - 0.05 * width, hi + 0.05 * width, 20001)
    vals = independent_objective(grid, *args)
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = minimize_scalar(
        lambda e: independent_objective(e, *args),
        bounds=(a, b),
        method="bounded",
        options={"xatol": 1e-13 * max(1.0, abs(grid[i]))},
    )
    best_eta, best_val = (res.x, res.fun) if res.fun <= vals[i] else (grid[i], vals[i])
    return float(best_eta), float(best_val)


def random_instance(rng: np.random.Generator, cap: float, kind: str):
    n_lo, n_up = int(rng.integers(1, 8)), int(rng.integers(1, 8))
    rho = float(10 ** rng.uniform(-1.5, 2.5))
    s_lo = rng.uniform(0.5, 5.0, n_lo)
    s_up = rng.uniform(0.5, 5.0, n_up)
    lam_max = cap if np.isfinite(cap) else 5.0
    lam_lo = rng.uniform(0, lam_max, n_lo) * (rng.random(n_lo) < 0.7)
    lam_up = rng.uniform(0, lam_max, n_up) * (rng.random(n_up) < 0.7)
    if kind == "overlap":  # rewards of the two levels interleave: constraints fight
        x_lo = rng.normal(0.0, 3.0, n_lo)
        x_up = rng.normal(0.5, 3.0, n_up)
    elif kind == "separated":  # ordered levels, usually slack, occasionally touching
        x_lo = rng.uniform(-5.0, 0.0, n_lo)
        x_up = rng.uniform(0.0, 5.0, n_up) + rng.uniform(0, 2)
        lam_lo *= 0.01
        lam_up *= 0.01
    else:  # reversed: every constraint is violated
        x_lo = rng.uniform(2.0, 6.0, n_lo)
        x_up = rng.uniform(-6.0, -2.0, n_up)
    return x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap


CAPS = (np.inf, 1.0, 0.2, 25.0)
KINDS = ("overlap", "separated", "reversed")
CASES = [(seed, cap, kind) for seed in range(30) for cap in CAPS for kind in KINDS]


@pytest.mark.parametrize("seed, cap, kind", CASES)
def test_matches_brute_force(seed, cap, kind):
    rng = np.random.default_rng([seed, CAPS.index(cap), KINDS.index(kind)])
    args = random_instance(rng, cap, kind)
    eta = minimize_reward_level(*args)
    assert np.isfinite(eta)
    check_minimiser(eta, args)


def curvature_at(eta, x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap) -> float:
    """f'' at eta (sum of rho/s^2 over rows strictly inside their quadratic region)."""
    in_lo = lam_lo + rho * (x_lo - eta) / s_lo
    in_up = lam_up + rho * (eta - x_up) / s_up
    return float(
        np.sum((rho / s_lo**2)[(in_lo > 0) & (in_lo < cap)])
        + np.sum((rho / s_up**2)[(in_up > 0) & (in_up < cap)])
    )


def check_minimiser(eta, args) -> None:
    x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap = args
    f_exact = independent_objective(eta, *args)
    eta_brute, f_brute = brute_force_min(args)
    tol = 1e-9 * max(1.0, abs(f_brute))
    assert f_exact <= f_brute + tol, (eta, f_exact, f_brute)
    assert abs(f_exact - f_brute) <= tol
    a = float(np.max(x_lo + s_lo * lam_lo / rho))
    b = float(np.min(x_up - s_up * lam_up / rho))
    if a <= b:  # flat minimum, every constraint slack with a zero multiplier: the midpoint
        assert eta == pytest.approx(0.5 * (a + b), rel=1e-12, abs=1e-12)
    elif curvature_at(eta_brute, *args) > 0:  # strictly convex at the minimum: unique minimiser
        scale = max(1.0, abs(eta_brute))
        assert abs(eta - eta_brute) <= 1e-6 * scale, (eta, eta_brute)
    # the module's own objective agrees with the definition
    assert reward_level_objective(eta, *args) == pytest.approx(f_exact, rel=1e-12, abs=1e-12)
    # first-order optimality: f' changes sign around eta
    d = reward_level_derivative
    step = 1e-7 * max(1.0, abs(eta))
    assert d(eta - step, *args) <= 1e-7
    assert d(eta + step, *args) >= -1e-7


def test_at_least_200_instances():
    assert len(CASES) >= 200


@pytest.mark.parametrize("seed", range(15))
@pytest.mark.parametrize("cap", [np.inf, 0.5, 5.0])
def test_vectorised_many_thresholds_match_brute_force(seed, cap):
    """minimize_reward_levels (used by the solver) solves every threshold exactly and independently."""
    rng = np.random.default_rng([seed, 7])
    n_groups = int(rng.integers(1, 6))
    parts, groups, uppers = [], [], []
    instances = []
    for _ in range(n_groups):
        args = random_instance(rng, cap, KINDS[int(rng.integers(0, 3))])
        instances.append(args)
    rho = instances[0][6]
    instances = [a[:6] + (rho, cap) for a in instances]  # one rho for all thresholds
    for j, (x_lo, lam_lo, s_lo, x_up, lam_up, s_up, _, _) in enumerate(instances):
        parts.append((np.r_[x_lo, x_up], np.r_[lam_lo, lam_up], np.r_[s_lo, s_up]))
        groups.append(np.full(x_lo.size + x_up.size, j))
        uppers.append(np.r_[np.zeros(x_lo.size, bool), np.ones(x_up.size, bool)])
    perm = rng.permutation(sum(g.size for g in groups))  # term order must not matter
    x, lam, s = (np.concatenate([p[i] for p in parts])[perm] for i in range(3))
    group, upper = np.concatenate(groups)[perm], np.concatenate(uppers)[perm]
    etas = minimize_reward_levels(x, lam, s, group, upper, n_groups, rho, cap)
    assert etas.shape == (n_groups,)
    for j, args in enumerate(instances):
        check_minimiser(float(etas[j]), args)
        # both take the closed-form minimiser of the same piece, from terms summed in another order
        assert etas[j] == pytest.approx(minimize_reward_level(*args), rel=1e-12, abs=1e-12)


def _many_thresholds(rng: np.random.Generator, cap: float, n_groups: int, n_terms: int = 8):
    """Concatenated random instances (one rho), shuffled; returns the vector form and the instances."""
    instances = []
    for _ in range(n_groups):
        kind = KINDS[int(rng.integers(0, 3))]
        while True:  # larger instances than the scalar tests: many breakpoints per threshold
            args = random_instance(rng, cap, kind)
            if args[0].size + args[3].size >= min(n_terms, 4):
                break
        instances.append(args)
    rho = instances[0][6]
    instances = [a[:6] + (rho, cap) for a in instances]
    x = np.concatenate([np.r_[a[0], a[3]] for a in instances])
    lam = np.concatenate([np.r_[a[1], a[4]] for a in instances])
    s = np.concatenate([np.r_[a[2], a[5]] for a in instances])
    group = np.concatenate([np.full(a[0].size + a[3].size, j) for j, a in enumerate(instances)])
    upper = np.concatenate(
        [np.r_[np.zeros(a[0].size, bool), np.ones(a[3].size, bool)] for a in instances]
    )
    perm = rng.permutation(x.size)
    return (x[perm], lam[perm], s[perm], group[perm], upper[perm], n_groups, rho, cap), instances


@pytest.mark.parametrize("seed", range(20))
@pytest.mark.parametrize("cap", [np.inf, 0.5, 5.0])
@pytest.mark.parametrize("start", ["exact", "near", "far", "zero"])
def test_newton_from_a_start_gives_the_exact_minimisers(seed, cap, start):
    """The warm-started path (bracketed Newton, sort fallback) returns what the sort returns."""
    rng = np.random.default_rng([seed, 11])
    vec, instances = _many_thresholds(rng, cap, n_groups=int(rng.integers(1, 8)))
    exact = minimize_reward_levels(*vec)
    guess = {
        "exact": exact,
        "near": exact + 1e-3 * rng.standard_normal(exact.size),
        "far": exact + 50.0 * rng.standard_normal(exact.size),
        "zero": np.zeros(exact.size),
    }[start]
    etas = minimize_reward_levels(*vec, start=guess)
    for j, args in enumerate(instances):
        check_minimiser(float(etas[j]), args)
        if curvature_at(float(exact[j]), *args) > 0:  # unique minimiser: the same number
            # Newton is exact on the minimiser's quadratic piece: the two differ by rounding only
            assert etas[j] == pytest.approx(exact[j], rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("cap", [np.inf, 2.0])
def test_flat_minimum_returns_midpoint(seed, cap):
    """All constraints slack with zero multiplier: f is flat on [max x_lo, min x_up]; the midpoint wins."""
    rng = np.random.default_rng(seed)
    n_lo, n_up = int(rng.integers(1, 6)), int(rng.integers(1, 6))
    x_lo = rng.uniform(-4, 1, n_lo)
    x_up = rng.uniform(2, 6, n_up)
    s_lo, s_up = rng.uniform(0.5, 3, n_lo), rng.uniform(0.5, 3, n_up)
    rho = float(10 ** rng.uniform(-1, 2))
    # small multipliers that keep every row inside the flat region
    lam_lo = rng.uniform(0, 0.1, n_lo) * rho / s_lo * 0.5
    lam_up = rng.uniform(0, 0.1, n_up) * rho / s_up * 0.5
    args = (x_lo, lam_lo, s_lo, x_up, lam_up, s_up, rho, cap)
    a = float(np.max(x_lo + s_lo * lam_lo / rho))
    b = float(np.min(x_up - s_up * lam_up / rho))
    assert a < b
    eta = minimize_reward_level(*args)
    assert eta == pytest.approx(0.5 * (a + b), rel=1e-12, abs=1e-12)
    # and it is a minimiser
    _, f_brute = brute_force_min(args)
    assert independent_objective(eta, *args) <= f_brute + 1e-9 * max(1.0, abs(f_brute))
    assert reward_level_derivative(eta, *args) == 0.0


def test_flat_minimum_zero_multipliers_simple():
    one = np.ones(1)
    eta = minimize_reward_level(
        np.array([1.0]), np.zeros(1), one, np.array([3.0]), np.zeros(1), one, 10.0
    )
    assert eta == 2.0
    eta = minimize_reward_level(
        np.array([1.0, -2.0, 0.5]),
        np.zeros(3),
        np.ones(3),
        np.array([4.0, 7.0]),
        np.zeros(2),
        np.ones(2),
        1.0,
        5.0,
    )
    assert eta == 2.5


def test_touching_levels_give_the_common_value():
    one = np.ones(1)
    eta = minimize_reward_level(
        np.array([2.0]), np.zeros(1), one, np.array([2.0]), np.zeros(1), one, 3.0
    )
    assert eta == pytest.approx(2.0)


def test_violated_pair_hard_constraints_closed_form():
    """One lower item above one upper item, lam = 0, C = inf: f = rho/2 ((x_lo-eta)^2/s_lo^2 + (eta-x_up)^2/s_up^2)."""
    x_lo, x_up, s_lo, s_up, rho = 3.0, -1.0, 1.0, 2.0, 4.0
    eta = minimize_reward_level(
        np.array([x_lo]),
        np.zeros(1),
        np.array([s_lo]),
        np.array([x_up]),
        np.zeros(1),
        np.array([s_up]),
        rho,
    )
    w_lo, w_up = 1 / s_lo**2, 1 / s_up**2
    assert eta == pytest.approx((w_lo * x_lo + w_up * x_up) / (w_lo + w_up), rel=1e-12)


def test_balanced_capped_plateau_is_a_minimiser():
    """Capped, strongly violated: both multipliers saturate and f' = C/s_up - C/s_lo = 0 on a whole interval."""
    one = np.ones(1)
    args = (np.array([10.0]), np.ones(1), one, np.array([-10.0]), np.ones(1), one, 1.0, 1.0)
    eta = minimize_reward_level(*args)
    _, f_brute = brute_force_min(args)
    assert independent_objective(eta, *args) <= f_brute + 1e-9 * max(1.0, abs(f_brute))
    assert -10.0 <= eta <= 10.0


def test_needs_items_on_both_sides():
    with pytest.raises(ValueError, match="both sides"):
        minimize_reward_level(
            np.zeros(0), np.zeros(0), np.zeros(0), np.ones(1), np.zeros(1), np.ones(1), 1.0
        )
