"""The tunable part of the learner: solver settings, slice budget, rating scale, tick period.

:class:`LearnerConfig` is what the node's parameters (:mod:`.parameters`) turn
into; :class:`~feedback_irl_ros.learner.core.LearnerCore` takes it at
construction and on every change (``configure``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from ..core.queries import DEFAULT_SCORER, SCORERS
from ..core.solvers import DEFAULT_MODEL, SolverSettings

__all__ = ["LearnerConfig"]


@dataclass(frozen=True)
class LearnerConfig:
    """The tunable part of the learner (node parameters).

    Attributes
    ----------
    settings : SolverSettings
        ``model``, ``l2``, ``rho``, ``multiplier_cap``, ``eps_abs``, ``eps_rel``.
    solve_time_budget : float
        Seconds one solver slice may take.
    max_stars : int
        Highest accepted star rating.
    solve_period : float
        Seconds between solver ticks (the lag warning's unit, :data:`LAG_WARN_PERIODS`).
    query_count : int
        Queries suggested after every converged solution of the likelihood model (0: none).
    query_scorer : str
        ``information_gain`` or ``volume_removal`` (:mod:`~feedback_irl_ros.core.queries`).
    query_budget : float
        Seconds of query scoring per tick of the node's query timer.
    """

    settings: SolverSettings = field(default_factory=lambda: SolverSettings(model=DEFAULT_MODEL))
    solve_time_budget: float = 0.5
    max_stars: int = 10
    solve_period: float = 1.0
    query_count: int = 10
    query_scorer: str = DEFAULT_SCORER
    query_budget: float = 0.05

    def __post_init__(self) -> None:
        if isinstance(self.query_count, bool) or not isinstance(self.query_count, int):
            raise ValueError(f"query_count: must be an integer >= 0, got {self.query_count!r}")
        if self.query_count < 0:
            raise ValueError(f"query_count: must be an integer >= 0, got {self.query_count!r}")
        if self.query_scorer not in SCORERS:
            raise ValueError(
                f"query_scorer: must be one of {', '.join(SCORERS)}, got {self.query_scorer!r}"
            )
        if not (math.isfinite(self.query_budget) and self.query_budget > 0):
            raise ValueError(
                f"query_budget: must be a finite number > 0, got {self.query_budget!r}"
            )
        if not (math.isfinite(self.solve_time_budget) and self.solve_time_budget > 0):
            raise ValueError(
                f"solve_time_budget: must be a finite number > 0, got {self.solve_time_budget!r}"
            )
        if not (math.isfinite(self.solve_period) and self.solve_period > 0):
            raise ValueError(
                f"solve_period: must be a finite number > 0, got {self.solve_period!r}"
            )
        if (
            isinstance(self.max_stars, bool)
            or not isinstance(self.max_stars, int)
            or self.max_stars < 1
        ):
            raise ValueError(f"max_stars: must be an integer >= 1, got {self.max_stars!r}")

    def slice_settings(self) -> SolverSettings:
        """The settings of a slice: a converged likelihood result brings its posterior when queries
        are suggested (:mod:`.queries`)."""
        wanted = self.query_count > 0 and self.settings.model == "likelihood"
        if wanted == self.settings.posterior:
            return self.settings
        return replace(self.settings, posterior=wanted)

    @staticmethod
    def solver_settings(
        *,
        l2: float,
        rho: float,
        multiplier_cap: float,
        eps_abs: float,
        eps_rel: float,
        model: str = DEFAULT_MODEL,
    ) -> SolverSettings:
        """SolverSettings from parameter values.

        ``multiplier_cap <= 0`` means no cap (hard constraints); ``l2 < 0`` the model's
        default (:data:`~feedback_irl_ros.core.solvers.MODEL_L2`).

        Raises
        ------
        ValueError
            Naming the offending field.
        """
        cap = None if multiplier_cap is None or multiplier_cap <= 0 else float(multiplier_cap)
        settings = SolverSettings(
            l2=None if l2 is None or l2 < 0 else float(l2),
            eps_abs=float(eps_abs),
            eps_rel=float(eps_rel),
            model=str(model),
        )
        if settings.model != "constraints":
            return settings  # rho and the cap are the constraints model's: the likelihood model has none
        return replace(settings, rho=float(rho), multiplier_cap=cap)
