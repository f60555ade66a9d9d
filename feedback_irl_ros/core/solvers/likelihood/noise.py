"""The learned operator noise of every source, with approximate 95% intervals.

The intervals come from the diagonal blocks of the curvature model
(:mod:`.curvature`): a Laplace approximation in each source's own parameters.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import expit

from ..types import NoiseEstimate
from .curvature import Curvature, curvature_at_hand, recent_curvature
from .objective import source_shared_at
from .priors import LOGIT_BOUND

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = ["curvature_sd", "noise_estimates"]


def noise_estimates(
    problem: LikelihoodProblem, x: np.ndarray, *, build: bool = True
) -> list[NoiseEstimate]:
    """Every source's noise at ``x``, with approximate 95% intervals.

    The intervals come from the curvature of the negative log posterior in that
    source's own parameters with everything else held fixed (a Laplace
    approximation conditional on ``theta``; it ignores their correlation with it).
    ``build=False``: from the model at hand (:func:`.curvature.curvature_at_hand`) only,
    and no intervals without one (for an iterate that is not a solution: a model over
    1,000,000 unscreened items takes 15 s).
    """
    model = recent_curvature(problem, x) if build else curvature_at_hand(problem, x)
    out: list[NoiseEstimate] = []
    for kind, sl, names, group in (
        ("preference", problem.sl_pref, problem.pref_sources, problem.pref_group),
        ("star_rating", problem.sl_star, problem.star_sources, problem.star_group),
    ):
        if not names or (kind == "star_rating" and not problem.n_eta):
            continue
        q = x[sl].reshape(-1, 2)
        sds = curvature_sd(model, sl, width=2)
        counts = np.bincount(group, minlength=len(names))
        for gi, name in enumerate(names):
            lb, le = q[gi]
            sd_b, sd_e = sds[gi]
            fixed = bool(problem.fixed[sl.start + 2 * gi])
            out.append(
                NoiseEstimate(
                    kind,
                    name,
                    int(counts[gi]),
                    rationality=float(math.exp(lb)),
                    rationality_interval=None if fixed else _interval(lb, sd_b, math.exp),
                    error_rate=float(expit(le)),
                    error_rate_interval=_interval(le, sd_e, expit),
                    fixed=fixed,
                )
            )
    if problem.oracle_sources:
        ls = x[problem.sl_oracle]
        sds = curvature_sd(model, problem.sl_oracle, width=1)
        counts = np.bincount(problem.oracle_group, minlength=len(problem.oracle_sources))
        for gi, name in enumerate(problem.oracle_sources):
            sd = sds[gi][0]
            out.append(
                NoiseEstimate(
                    "oracle",
                    name,
                    int(counts[gi]),
                    noise_scale=float(math.exp(ls[gi])),
                    noise_scale_interval=_interval(ls[gi], sd, math.exp),
                )
            )
    if problem.demo_sources:  # each demonstrating source's rationality and lapse rate
        shared = (
            source_shared_at(problem, x, problem.evaluate(x, terms=True)[3])
            if len(problem.demo_sources) > 1
            else None
        )
        q = x[problem.sl_demo].reshape(-1, 2)
        sds = curvature_sd(model, problem.sl_demo, width=2)
        counts = problem.demo_counts()
        cap = problem.demo_lapse_cap
        for gi, name in enumerate(problem.demo_sources):
            lb, le = q[gi, 0], float(np.clip(q[gi, 1], -LOGIT_BOUND, LOGIT_BOUND))
            fixed = bool(problem.fixed[problem.sl_demo.start + 2 * gi])
            out.append(
                NoiseEstimate(
                    "demonstration",
                    name,
                    int(counts[gi]),
                    rationality=float(math.exp(lb)),
                    rationality_interval=None if fixed else _interval(lb, sds[gi][0], math.exp),
                    error_rate=float(cap * expit(le)),
                    error_rate_interval=_interval(le, sds[gi][1], lambda u: cap * expit(u)),
                    fixed=fixed,
                    other_reward=None if shared is None or gi == 0 else float(1.0 - shared[gi]),
                )
            )
    return out


def _interval(centre: float, sd: float, to_value) -> tuple[float, float] | None:
    """The 95% interval ``to_value(centre -+ 1.96 sd)``; None without a standard deviation."""
    if math.isnan(sd):
        return None
    return float(to_value(centre - 1.96 * sd)), float(to_value(centre + 1.96 * sd))


def curvature_sd(model: Curvature | None, sl: slice, width: int) -> np.ndarray:
    """Standard deviations of each group's parameters from the diagonal blocks of the curvature model
    (NaN without one)."""
    n = (sl.stop - sl.start) // width
    if model is None:
        return np.full((n, width), np.nan)
    matrix = model.matrix
    out = np.full((n, width), np.inf)
    for gi in range(n):
        lo = sl.start + width * gi
        m = matrix[lo : lo + width, lo : lo + width]
        try:
            cov = np.linalg.inv(m)
            diag = np.diag(cov)
            out[gi] = np.sqrt(np.where(diag > 0, diag, np.inf))
        except np.linalg.LinAlgError:
            pass
    return out
