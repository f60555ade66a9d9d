"""The noise model's priors and fixed constants, and the one numeric helper its terms share.

See :mod:`feedback_irl_ros.core.solvers.likelihood` for the model and why these priors.
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_expit

__all__ = [
    "BAND_PRIOR",
    "DEMO_EPS_PRIOR",
    "DEMO_LOG_BETA_PRIOR_SD",
    "DEMO_TRUSTED",
    "EPS_PRIOR",
    "LOGIT_BOUND",
    "LOG_BETA_PRIOR_SD",
    "NOISY_KINDS",
    "ORACLE_FLOOR",
    "demo_lapse_mode",
    "log_diff_sigmoid",
]

#: Prior of every rating band's width in logits, ``log(beta * gap) ~ Normal(log 4, 3^2)``: weak, and
#: without it a band whose ratings are all called random shrinks or grows without bound (002).
BAND_PRIOR = (float(np.log(4.0)), 3.0)
#: Prior standard deviation of ``log beta`` (rationality relative to the demonstrator).
LOG_BETA_PRIOR_SD = 0.5
#: ``Beta(a, b)`` prior of every error rate.
EPS_PRIOR = (2.0, 18.0)
#: ``Beta(a, b)`` prior of every demonstrating source's lapse rate (the probability that a
#: demonstration is a uniform-policy walk rather than the operator's).
DEMO_EPS_PRIOR = (2.0, 18.0)
#: The lapse rates' prior support is ``[0, 1 - DEMO_TRUSTED / N]`` with ``N`` trajectory
#: demonstrations: up to this many, every demonstration is the operator's (see
#: :func:`.objective.demonstration_terms`), and the share that can be lapses grows with ``N``.
DEMO_TRUSTED = 3
#: Prior standard deviation of a demonstrating source's ``log beta`` (relative to the first source).
DEMO_LOG_BETA_PRIOR_SD = 1.0
#: One pseudo-residual of this fraction of the oracle values' RMS regularises ``sigma``.
ORACLE_FLOOR = 0.01
#: Kinds with a (rationality, error rate) pair per source, then oracle (noise scale per source).
NOISY_KINDS = ("preference", "star_rating", "oracle")
#: Error rates stay in [2e-9, 1 - 2e-9]: their logits are clipped to this bound.
LOGIT_BOUND = 20.0


def log_diff_sigmoid(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``log(sigmoid(a) - sigmoid(b))`` for ``a > b`` (``a`` may be ``+inf``, ``b`` ``-inf``)."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        gap = np.log(-np.expm1(b - a))
    return log_expit(a) + log_expit(-b) + np.where(np.isfinite(b - a), gap, 0.0)


def demo_lapse_mode(counts: np.ndarray) -> np.ndarray:
    """The mode of :data:`DEMO_EPS_PRIOR` for sources of ``counts`` demonstrations each (a start)."""
    a, b = DEMO_EPS_PRIOR
    return np.full(np.shape(counts), (a - 1.0) / (a + b - 2.0))
