"""The likelihood model's Laplace posterior as a self-contained, picklable object.

Query scoring (:mod:`feedback_irl_ros.core.queries`) needs the posterior of a solution, not the
problem behind it: the node's solver lives in a worker process, and the scoring runs in the
parent, so the posterior crosses a pipe.  :func:`laplace_posterior` takes what is already at hand
at a solution (the factored curvature model the report built for the noise intervals) and
:meth:`LaplacePosterior.covariance` inverts it later, a block of columns at a time, where the
scoring runs.  The covariance is that of :class:`.predictive.PredictorCovariance`: over ``theta``,
the cut points and every rationality, with a reference rationality held.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import cho_solve
from scipy.special import expit

from .curvature import recent_curvature
from .priors import LOGIT_BOUND

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = ["COVARIANCE_BLOCK", "LaplacePosterior", "SourceNoise", "laplace_posterior"]

#: Columns of ``M^-1`` solved per step of :meth:`LaplacePosterior.covariance_steps` (a 32x32 grid has
#: 1,024 features: its whole inverse is ``cho_solve`` of 1,024 right-hand sides, 32 steps of these).
COVARIANCE_BLOCK = 32


@dataclass(frozen=True)
class SourceNoise:
    """One station's learned noise of one kind: rationality ``beta``, error rate ``eps`` and where its
    ``log beta`` sits in the posterior covariance (-1: held fixed, the reference)."""

    beta: float
    eps: float
    index: int
    n_items: int


@dataclass
class LaplacePosterior:
    """``N(x, M^-1)`` of a likelihood-model solution, restricted to what answers depend on.

    Attributes
    ----------
    theta : (K,) ndarray
    eta : (L-1,) ndarray
        Cut points between the star levels ``levels``.
    levels : (L,) ndarray
        The non-empty star levels (ratings as given).
    noise : dict
        ``noise[kind][source]`` is a :class:`SourceNoise` (kinds ``"preference"`` and ``"star_rating"``).
    n_items : int
        Feedback items of the solution.
    """

    theta: np.ndarray
    eta: np.ndarray
    levels: np.ndarray
    noise: dict[str, dict[str, SourceNoise]]
    n_items: int
    _factor: np.ndarray | None = field(default=None, repr=False)
    _matrix: np.ndarray | None = field(default=None, repr=False)
    _cols: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    _held: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)
    _eta_jacobian: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)
    _cov: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_features(self) -> int:
        """``K``."""
        return int(self.theta.size)

    @property
    def n_eta(self) -> int:
        """Cut points."""
        return int(self.eta.size)

    def source_noise(self, kind: str, source: str | None) -> SourceNoise | None:
        """The noise of ``source`` for ``kind``; for an unknown or no source, the source with the most
        items of that kind (None when the kind has no answers yet)."""
        table = self.noise.get(kind, {})
        if not table:
            return None
        if source is not None and source in table:
            return table[source]
        if source is None and "" in table:
            return table[""]
        return max(table.values(), key=lambda n: n.n_items)

    def covariance_steps(self, block: int = COVARIANCE_BLOCK) -> Iterator[None]:
        """Compute :meth:`covariance`, yielding after each block of ``block`` columns (for a budget)."""
        if self._cov is not None:
            return
        cols = self._cols
        n = cols.size
        if self._factor is not None:
            size = self._factor.shape[0]
            inverse = np.empty((n, n))
            for start in range(0, n, block):
                part = cols[start : start + block]
                rhs = np.zeros((size, part.size))
                rhs[part, np.arange(part.size)] = 1.0
                inverse[:, start : start + part.size] = cho_solve(
                    (self._factor, True), rhs, check_finite=False
                )[cols]
                yield
        else:
            assert self._matrix is not None
            inverse = np.linalg.pinv(self._matrix)[np.ix_(cols, cols)]
            yield
        inverse[self._held, :] = 0.0
        inverse[:, self._held] = 0.0
        # from (eta_0, log gaps) to the cut points themselves: the Jacobian touches the eta block only
        k, n_eta = self.n_features, self.n_eta
        if n_eta:
            eta = slice(k, k + n_eta)
            jac = self._eta_jacobian
            inverse[eta, :] = jac @ inverse[eta, :]
            inverse[:, eta] = inverse[:, eta] @ jac.T
        self._cov = inverse
        self._factor = self._matrix = None  # the covariance is all that is needed from here on

    def covariance(self) -> np.ndarray:
        """The covariance over ``theta (K) | eta (L-1) | log beta of each source`` (see :class:`SourceNoise`)."""
        for _ in self.covariance_steps():
            pass
        assert self._cov is not None
        return self._cov

    @property
    def size(self) -> int:
        """Rows of :meth:`covariance`."""
        return int(self._cols.size) if self._cov is None else int(self._cov.shape[0])


def laplace_posterior(problem: LikelihoodProblem, x: np.ndarray) -> LaplacePosterior:
    """The Laplace posterior at ``x`` from the curvature model at hand (built if there is none).

    The heavy part, inverting the model, is left to :meth:`LaplacePosterior.covariance`.
    """
    model = recent_curvature(problem, x)
    k, sl = problem.n_features, problem.sl_eta
    noise: dict[str, dict[str, SourceNoise]] = {"preference": {}, "star_rating": {}}
    beta_cols: list[int] = []
    for kind, block, names, group in (
        ("preference", problem.sl_pref, problem.pref_sources, problem.pref_group),
        ("star_rating", problem.sl_star, problem.star_sources, problem.star_group),
    ):
        if kind == "star_rating" and not problem.n_eta:
            continue
        counts = np.bincount(group, minlength=len(names))
        q = x[block].reshape(-1, 2)
        for gi, name in enumerate(names):
            col = block.start + 2 * gi
            index = -1 if problem.fixed[col] else k + problem.n_eta + len(beta_cols)
            if index >= 0:
                beta_cols.append(col)
            noise[kind][name] = SourceNoise(
                beta=float(np.exp(q[gi, 0])),
                eps=float(expit(np.clip(q[gi, 1], -LOGIT_BOUND, LOGIT_BOUND))),
                index=index,
                n_items=int(counts[gi]),
            )
    cols = np.r_[0:k, sl.start : sl.stop, np.asarray(beta_cols, dtype=np.int64)].astype(np.int64)
    return LaplacePosterior(
        theta=x[problem.sl_theta].copy(),
        eta=problem.eta_of(x).copy(),
        levels=problem.levels.copy(),
        noise=noise,
        n_items=problem.n_items,
        _factor=None if model.factor is None else np.tril(model.factor[0]),
        _matrix=model.matrix.copy() if model.factor is None else None,
        _cols=cols,
        _held=np.zeros(cols.size, dtype=bool),
        _eta_jacobian=problem.eta_jacobian(x),
    )
