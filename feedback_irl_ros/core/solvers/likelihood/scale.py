"""The likelihood model's scale curve: the reward and cut points times ``e^s``, the rationalities times ``e^-s``.

Every preference and rating depends on the reward only through ``beta (r_a - r_b)``
and ``beta (eta_k - r)``, so moving along this curve leaves their probabilities
unchanged; only the demonstrations, the oracle values and the priors see it.
:func:`scale_step` minimises the negative log posterior along it, which the
quasi-Newton steps of :mod:`.optimize` would otherwise crawl along.

Without demonstrations and oracle values one rationality is the fixed reference
(:meth:`.problem.LikelihoodProblem._layout`); the curve then leaves it at 1, so the
reference source's answers do change along it, and with consistent answers only the
weak ``l2`` prior stops their likelihood from growing with the scale.  That optimum
is the model's answer; the curve is where the quasi-Newton steps crawl to it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = ["SCALE_STEP_EVALUATIONS", "SCALE_STEP_PAUSE", "scale_step", "scale_tangent", "scaled"]

#: Evaluations of one :func:`scale_step` at most.
SCALE_STEP_EVALUATIONS = 6
#: Chunks a scale step is skipped for after one that found the scale already right (``|s| < 0.01``).
SCALE_STEP_PAUSE = 2


def scaled(problem: LikelihoodProblem, x: np.ndarray, s: float) -> np.ndarray:
    """``x`` moved along the scale curve by ``s``: the reward and cut points times ``e^s``, every
    rationality times ``e^-s`` (their products, and with them every preference and rating, unchanged)."""
    y = x.copy()
    y[problem.sl_theta] *= math.exp(s)
    if problem.n_eta:
        y[problem.sl_eta.start] *= math.exp(s)
        y[problem.sl_eta.start + 1 : problem.sl_eta.stop] += s  # the log gaps
    y[problem.sl_pref.start : problem.sl_pref.stop : 2] -= s
    y[problem.sl_star.start : problem.sl_star.stop : 2] -= s
    y[problem.fixed] = x[problem.fixed]  # a fixed reference rationality stays where it is
    return y


def scale_tangent(problem: LikelihoodProblem, x: np.ndarray) -> np.ndarray:
    """``d x(s) / ds`` of :func:`scaled` at ``s = 0``."""
    t = np.zeros_like(x)
    t[problem.sl_theta] = x[problem.sl_theta]
    if problem.n_eta:
        t[problem.sl_eta.start] = x[problem.sl_eta.start]
        t[problem.sl_eta.start + 1 : problem.sl_eta.stop] = 1.0
    t[problem.sl_pref.start : problem.sl_pref.stop : 2] = -1.0
    t[problem.sl_star.start : problem.sl_star.stop : 2] = -1.0
    t[problem.fixed] = 0.0
    return t


def scale_step(
    problem: LikelihoodProblem,
    x: np.ndarray,
    value: float,
    grad: np.ndarray,
    tolerance: float = 0.0,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[np.ndarray, float]:
    """Minimise the negative log posterior along the scale curve :func:`scaled` through ``x``.

    Along that curve the preferences and ratings do not change; only the demonstrations,
    the oracle values and the priors do, and they are weak when demonstrations are few.
    The curvature model of :meth:`LikelihoodProblem.gauss_newton` leaves that direction
    to them, so quasi-Newton steps crawl along it: on a 16x16 grid with 2 demonstrations
    and 2,500 clean preferences and ratings, ``|theta|`` grew from 33 to 130 over 500
    evaluations, 90% of the solve.  A one-dimensional safeguarded secant search on the
    curve's slope takes that walk in a few evaluations.
    Without demonstrations and oracle values (a fixed reference rationality, kept fixed on
    the curve) the walk is longer still, to the scale the ``l2`` prior sets (issue #19).

    Returns ``(x, s)``: the best point found (``x`` itself, ``s = 0``, if none is lower)
    and how far it moved.  Not used when the slope along the curve is
    within ``tolerance`` (the optimizer's gradient tolerance) times the length of its
    tangent: new answers do not change that slope (their probabilities are constant on the
    curve, but for a fixed reference's), so a warm call after a few new items starts there, and a search would cost full
    evaluations off the screen's ball (at 1,000,000 items a +1 slice took 1.96 s with one,
    0.25 s without).
    """
    if not (problem.pref.shape[0] or problem.n_eta):
        return x, 0.0
    tangent = scale_tangent(problem, x)
    slope0 = float(grad @ tangent)
    if not np.isfinite(slope0) or abs(slope0) <= tolerance * float(np.linalg.norm(tangent)):
        return x, 0.0
    best_x, best_v, best_s = x, value, 0.0
    a, slope_a = 0.0, slope0
    b = -math.copysign(0.1, slope0)
    bracket: tuple[float, float, float, float] | None = None  # (lo, slope_lo, hi, slope_hi)
    for evaluation in range(SCALE_STEP_EVALUATIONS):
        if evaluation and should_stop is not None and should_stop():
            break  # a bounded call: the best point so far
        y = scaled(problem, x, b)
        v, g = problem.evaluate(y)
        slope_b = float(g @ scale_tangent(problem, y))
        if not (np.isfinite(v) and np.isfinite(slope_b)):
            b = 0.5 * (a + b)  # too far: back off
            continue
        if v < best_v:
            best_x, best_v, best_s = y, v, b
        if abs(slope_b) <= 0.05 * abs(slope0):
            break
        if bracket is None and math.copysign(1.0, slope_b) == math.copysign(1.0, slope0):
            # not past the minimum yet: secant extrapolation, between 1x and 4x the last stride
            stride = b - a
            if slope_a != slope_b:
                nxt = b - slope_b * (b - a) / (slope_b - slope_a)
            else:
                nxt = b + 4.0 * stride
            lo, hi = sorted((b + stride, b + 4.0 * stride))
            a, slope_a, b = b, slope_b, float(np.clip(nxt, lo, hi))
            continue
        if bracket is None:
            bracket = (a, slope_a, b, slope_b)
        else:  # keep the end whose slope has the other sign
            lo, s_lo, hi, s_hi = bracket
            if math.copysign(1.0, slope_b) == math.copysign(1.0, s_lo):
                bracket = (b, slope_b, hi, s_hi)
            else:
                bracket = (lo, s_lo, b, slope_b)
        lo, s_lo, hi, s_hi = bracket
        b = lo - s_lo * (hi - lo) / (s_hi - s_lo)  # the secant inside the bracket
        if not min(lo, hi) < b < max(lo, hi):
            b = 0.5 * (lo + hi)
    return best_x, best_s
