"""The constraints model's run: the iterate and the loop's bookkeeping, kept between calls.

A :class:`Run` starts from a state (cold, or a warm start with its multipliers
padded to the grown blocks) and carries what the outer loop needs from one call
to the next: the iterate, ``rho``, the residual history for infeasibility
detection, the motion of the last outer iteration (the next screen's radius) and
an outer iteration a deadline cut short (:class:`Iteration`, continued by the
next call).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...lbfgs import LBFGSMemory
from ..types import BLOCKS, SolverSettings, SolverState
from .penalty_model import StructuredLBFGS
from .workspace import Workspace

__all__ = ["Iteration", "Run", "initial_dual_tol", "initial_state"]


def initial_state(
    ws: Workspace, settings: SolverSettings, state: SolverState | None
) -> SolverState:
    """The state a call starts from: cold, or ``state`` with its multipliers padded to the grown blocks."""
    k = ws.mdp.n_features
    sizes = ws.rows.block_sizes()
    if state is None:
        return SolverState(
            theta=np.zeros(k),
            eta=np.zeros(ws.rows.n_thresholds),
            levels=ws.rows.levels.copy(),
            multipliers={b: np.zeros(sizes[b]) for b in BLOCKS},
            rho=settings.rho,
        )
    if state.theta.shape != (k,):
        raise ValueError(f"state.theta: expected shape ({k},), got {state.theta.shape}")
    lam = {}
    grown = False
    for b in BLOCKS:
        old = np.asarray(state.multipliers.get(b, np.zeros(0)), float)
        if old.size > sizes[b]:
            raise ValueError(
                f"state.multipliers[{b!r}]: has {old.size} rows but the feedback has {sizes[b]}; "
                "a state can only be resumed on the same or a grown feedback set"
            )
        grown |= old.size < sizes[b]
        lam[b] = np.concatenate([old, np.zeros(sizes[b] - old.size)])
    # resuming a cut-short solve continues with its penalty; after new constraints arrived, restart from
    # the initial one: the new rows start at lam = 0 and are violated, and a large penalty on violated
    # rows makes the first theta-steps crawl (measured: 265 vs 99 evaluations after +1% at 32x32)
    rho = float(np.clip(settings.rho if grown else state.rho, settings.rho_min, settings.rho_max))
    return SolverState(
        theta=state.theta.astype(float).copy(),
        eta=state.eta.copy(),
        levels=state.levels.copy(),
        multipliers=lam,
        rho=rho,
        total_iterations=state.total_iterations,
        memory=state.memory,
    )


@dataclass
class Iteration:
    """An outer iteration whose theta-step a deadline cut short; the next call continues it.

    ``model`` (the structured quasi-Newton model with its factorization) stays
    valid while the rows, the multipliers and ``rho`` are unchanged; ``current``
    is the theta-step objective's last evaluation, at the run's ``theta``.
    """

    gtol: float
    inner_done: int = 0
    model: StructuredLBFGS | None = None
    current: tuple | None = None


@dataclass
class Run:
    """The iterate and the loop's bookkeeping, which a :class:`ConstraintSolver` keeps between calls."""

    theta: np.ndarray
    eta: np.ndarray
    lam: np.ndarray  # one multiplier per row id (append order)
    rho: float
    total_iterations: int
    memory: LBFGSMemory
    warm: bool
    r_prim_norm: float
    dual_tol: float
    r_prim: float = np.inf
    r_dual: float = np.inf
    history: list = field(default_factory=list)
    rho_max_since: int | None = None
    unsolved_at: int = 0  # the last iteration whose theta-step stopped short of its tolerance
    theta_before: np.ndarray | None = (
        None  # theta and eta at the start of the previous outer iteration
    )
    eta_before: np.ndarray | None = None
    last_good: tuple = ()
    inflight: Iteration | None = None
    restart_pending: bool = False  # start the next iteration as a fresh warm call would
    grown: bool = False  # ... with the initial penalty (the feedback grew)

    @classmethod
    def start(cls, ws: Workspace, settings: SolverSettings, state: SolverState | None) -> Run:
        """A run from ``state`` (None: cold), as every call of the functional ``solve`` starts."""
        st = initial_state(ws, settings, state)
        lam = np.clip(ws.rows.flatten(st.multipliers), ws.lo, ws.cap)
        lam[~ws.active] = 0.0
        eta = ws.eta_step(st.theta, lam, st.rho)
        run = cls(
            theta=st.theta,
            eta=eta,
            lam=lam,
            rho=st.rho,
            total_iterations=st.total_iterations,
            memory=st.memory if st.memory is not None else LBFGSMemory(settings.lbfgs_memory),
            warm=state is not None,
            # cold: loose first theta-steps (the multipliers are far off anyway); warm: accurate from the start
            r_prim_norm=np.inf if state is None else 1.0,
            dual_tol=initial_dual_tol(ws, settings),
        )
        run.eta_before = eta
        run.last_good = (run.theta.copy(), eta.copy(), lam.copy())
        return run

    def restart(self, ws: Workspace, settings: SolverSettings) -> None:
        """Start the next outer iteration as a warm call from the current iterate would (after growth or
        a settings change): the initial penalty if the feedback grew, fresh residual history and screen ball."""
        rho = settings.rho if self.grown else self.rho
        self.rho = float(np.clip(rho, settings.rho_min, settings.rho_max))
        self.lam = np.clip(self.lam, ws.lo, ws.cap)
        self.lam[~ws.active] = 0.0
        self.eta = ws.eta_step(self.theta, self.lam, self.rho)
        self.warm, self.r_prim_norm, self.dual_tol = True, 1.0, initial_dual_tol(ws, settings)
        self.r_prim = self.r_dual = np.inf
        self.history, self.rho_max_since, self.unsolved_at = [], None, 0
        self.theta_before, self.eta_before = None, self.eta
        self.last_good = (self.theta.copy(), self.eta.copy(), self.lam.copy())
        self.restart_pending = self.grown = False


def initial_dual_tol(ws: Workspace, settings: SolverSettings) -> float:
    return settings.eps_abs + settings.eps_rel * max(
        1.0, float(np.abs(ws.phi_hat).max(initial=0.0))
    )
