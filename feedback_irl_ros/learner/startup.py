"""Building a learner from its parameter values: world model, store, solver backend, reload.

Whatever can stop a learner from starting is raised as :class:`StartupError`
with a message for the operator (a node process exits with status 2 on it,
:mod:`feedback_irl_ros.nodes.run`); resources opened before the failure are
closed again.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..core.mdp import MDP
from ..io.store import (
    FeedbackStore,
    MDPSignature,
    StoreCorruptError,
    StoreError,
    StoreMismatchError,
    default_store_path,
)
from ..offline import load_mdp_spec
from .backends import InlineSolver, ProcessSolver, SolverBackend
from .core import LearnerCore
from .parameters import CONFIG_PARAMETERS, config_from_parameters
from .reports import ReloadReport

__all__ = [
    "StartupError",
    "build_learner",
    "is_off",
    "make_backend",
    "mdp_from_spec",
    "open_store",
    "resolve_store_path",
]

#: Values of ``store_path`` / ``record_path`` that mean "none".
_OFF = ("", "none", "None", "NONE", "off")


class StartupError(RuntimeError):
    """The learner (or another node) cannot start: bad parameter, MDP or store; exit status 2."""


def mdp_from_spec(spec: str) -> MDP:
    """Load the world model named by the ``mdp`` parameter.

    Parameters
    ----------
    spec : str
        ``"gridworld"`` / ``"gridworld:N"`` (the paper's ``N x N`` gridworld) or
        the path of an ``.npz`` file written by :func:`~feedback_irl_ros.core.mdp.save_mdp`.

    Raises
    ------
    StartupError
        Malformed spec, missing or invalid file.
    """
    try:
        return load_mdp_spec(spec)
    except ValueError as exc:
        raise StartupError(str(exc)) from None


def is_off(value: str) -> bool:
    """Whether a ``store_path`` / ``record_path`` value means "none" (``""``, ``"none"``, ``"off"``)."""
    return str(value).strip() in _OFF


def resolve_store_path(value: str) -> Path | None:
    """The ``store_path`` parameter as a path; ``""``/``"none"`` mean no store, ``"default"`` the XDG default."""
    value = str(value).strip()
    if value in _OFF:
        return None
    if value == "default":
        return default_store_path()
    return Path(value).expanduser()


def open_store(path: Path, mdp: MDP) -> FeedbackStore:
    """Open (or create) the feedback store at ``path`` for ``mdp``.

    Raises
    ------
    StartupError
        The store was written for another MDP, is corrupt or cannot be opened.
    """
    try:
        return FeedbackStore(path, MDPSignature.from_mdp(mdp))
    except StoreMismatchError as exc:
        raise StartupError(f"refusing the feedback store: {exc}") from None
    except StoreCorruptError as exc:
        raise StartupError(f"corrupt feedback store: {exc}") from None
    except StoreError as exc:
        raise StartupError(f"cannot open the feedback store: {exc}") from None


def make_backend(mdp: MDP, process: bool) -> SolverBackend:
    """A :class:`~.backends.ProcessSolver` (``process``) or an :class:`~.backends.InlineSolver`.

    Raises
    ------
    StartupError
        The worker process cannot start.
    """
    try:
        return ProcessSolver(mdp) if process else InlineSolver(mdp)
    except Exception as exc:
        raise StartupError(
            f"cannot start the solver worker process: {exc} "
            "(set solver_process:=false to solve in a thread)"
        ) from None


def build_learner(
    values: Mapping[str, Any],
    on_checkpoint: Callable[[np.ndarray, np.ndarray], None] | None = None,
) -> tuple[LearnerCore, ReloadReport | None]:
    """A :class:`~.core.LearnerCore` from the node's parameter values, its store replayed.

    Parameters
    ----------
    values : mapping of str to value
        ``mdp``, ``store_path``, ``solver_process`` and every name of
        :data:`~.parameters.CONFIG_PARAMETERS`.
    on_checkpoint : callable, optional
        Receives the checkpointed ``(theta, policy)`` before the store is replayed
        (:meth:`~.core.LearnerCore.reload`).

    Returns
    -------
    core : LearnerCore
    report : ReloadReport or None
        What the reload found (None without a store).

    Raises
    ------
    StartupError
        Bad MDP, config, store or solver worker (whatever was opened is closed again).
    """
    spec = str(values["mdp"])
    mdp = mdp_from_spec(spec)
    try:
        config = config_from_parameters({k: values[k] for k in CONFIG_PARAMETERS})
    except ValueError as exc:
        raise StartupError(f"invalid parameter: {exc}") from None
    path = resolve_store_path(values["store_path"])
    store = open_store(path, mdp) if path is not None else None
    try:
        solver = make_backend(mdp, bool(values["solver_process"]))
    except StartupError:
        if store is not None:
            store.close()
        raise
    core = LearnerCore(mdp, config, store=store, mdp_spec=spec, solver=solver)
    if store is None:
        return core, None
    try:
        report = core.reload(on_checkpoint)
    except StoreError as exc:
        core.close()
        raise StartupError(f"cannot read the feedback store: {exc}") from None
    return core, report
