"""Building a learner from its parameter values: world model, store, solver backend, reload.

Whatever can stop a learner from starting is raised as :class:`StartupError`
with a message for the operator (a node process exits with status 2 on it,
:mod:`feedback_irl_ros.nodes.run`); resources opened before the failure are
closed again.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.mdp import MDP
from ..core.mdp_spec import load_mdp_spec
from ..io.signing import Keyring, SignaturePolicy, SigningError
from ..io.store import (
    FeedbackStore,
    MDPSignature,
    StoreCorruptError,
    StoreError,
    StoreLockedError,
    StoreMismatchError,
    default_store_path,
    legacy_default_store_path,
)
from .backends import InlineSolver, ProcessSolver, SolverBackend
from .core import LearnerCore
from .parameters import CONFIG_PARAMETERS, config_from_parameters
from .reports import ReloadReport

__all__ = [
    "LEGACY_STORE_OWNER",
    "StartupError",
    "StoreLocation",
    "build_learner",
    "is_off",
    "make_backend",
    "mdp_from_spec",
    "open_store",
    "resolve_store_path",
    "signature_policy",
]

#: Values of ``store_path`` / ``record_path`` that mean "none".
_OFF = ("", "none", "None", "NONE", "off")


#: The node that keeps using the shared default store of earlier versions when it exists (the learner
#: under its own name in the root namespace): see :func:`resolve_store_path`.
LEGACY_STORE_OWNER = "/feedback_irl"


class StartupError(RuntimeError):
    """The learner (or another node) cannot start: bad parameter, MDP or store; exit status 2.

    Attributes
    ----------
    logger_name : str or None
        The logger of the node that could not start, when the node got as far as having one
        (set by the node): the process reports the error once, under that name.
    """

    logger_name: str | None = None


@dataclass(frozen=True)
class StoreLocation:
    """Where a learner keeps its store, and what to tell the operator about the choice.

    Attributes
    ----------
    path : Path or None
        The store's file; None: no store.
    note : str or None
        A line for the log when the choice needs one (an old shared store, see
        :func:`resolve_store_path`).
    warn : bool
        Whether ``note`` is a warning (feedback the operator may want to move) rather than information.
    """

    path: Path | None
    note: str | None = None
    warn: bool = False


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


def resolve_store_path(value: str, node: str = LEGACY_STORE_OWNER) -> StoreLocation:
    """Where the ``store_path`` parameter of the node ``node`` puts its store.

    ``""``/``"none"`` mean no store, a path is that path, and ``"default"`` the
    node's own default store, :func:`~feedback_irl_ros.io.store.default_store_path`
    of its fully qualified name (``<data>/<namespace>/<name>/feedback.sqlite3``), so
    that two learners never share a store by default.

    Earlier versions put every learner's default store at ``<data>/feedback.sqlite3``
    (:func:`~feedback_irl_ros.io.store.legacy_default_store_path`).  When that file
    exists and the node's own default store does not:

    * :data:`LEGACY_STORE_OWNER` (``/feedback_irl``, the learner as ``ros2 run``
      starts it) keeps using it, and the note says so;
    * any other node starts its own store, and the note warns that the old one
      exists and how to take it over.  Nothing is moved or deleted.

    Raises
    ------
    StartupError
        ``node`` is not a fully qualified node name (with ``"default"``).
    """
    value = str(value).strip()
    if value in _OFF:
        return StoreLocation(None)
    if value != "default":
        return StoreLocation(Path(value).expanduser())
    try:
        own = default_store_path(node)
    except ValueError as exc:
        raise StartupError(f"store_path: {exc}") from None
    legacy = legacy_default_store_path()
    if own.exists() or not legacy.exists():
        return StoreLocation(own)
    if node == LEGACY_STORE_OWNER:
        return StoreLocation(
            legacy,
            f"store_path 'default': using {legacy}, the shared default store of earlier versions, "
            f"which this node ({node}) keeps; the default of every other learner is now its own "
            f"(this one's would be {own})",
        )
    return StoreLocation(
        own,
        f"store_path 'default' is now one store per node: {own}. The shared default store of "
        f"earlier versions, {legacy}, stays where it is for {LEGACY_STORE_OWNER}; to continue "
        f"this node from its feedback, stop the learners and move or copy it here (with its "
        f"-wal file if there is one), or set store_path:={legacy}",
        warn=True,
    )


def open_store(path: Path, mdp: MDP, owner: str = "") -> FeedbackStore:
    """Open (or create) the feedback store at ``path`` for ``mdp``, as ``owner`` (a node's name).

    Raises
    ------
    StartupError
        The store is in use by another learner, was written for another MDP, is corrupt or
        cannot be opened.
    """
    try:
        return FeedbackStore(path, MDPSignature.from_mdp(mdp), owner=owner)
    except StoreLockedError as exc:
        raise StartupError(
            f"refusing the feedback store: {exc}; give each learner its own store_path"
        ) from None
    except StoreMismatchError as exc:
        raise StartupError(f"refusing the feedback store: {exc}") from None
    except StoreCorruptError as exc:
        raise StartupError(f"corrupt feedback store: {exc}") from None
    except StoreError as exc:
        raise StartupError(f"cannot open the feedback store: {exc}") from None


def signature_policy(keyring: str, require_signed: bool) -> SignaturePolicy:
    """The :class:`~feedback_irl_ros.io.signing.SignaturePolicy` of the ``keyring`` and ``require_signed`` parameters.

    Raises
    ------
    StartupError
        An unreadable or malformed keyring, or ``require_signed`` without one.
    """
    path = str(keyring).strip()
    try:
        ring = None if is_off(path) else Keyring.load(Path(path).expanduser())
        return SignaturePolicy(ring, require_signed)
    except SigningError as exc:
        raise StartupError(f"invalid parameter {exc}") from None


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
    *,
    store: StoreLocation,
    owner: str = "",
) -> tuple[LearnerCore, ReloadReport | None]:
    """A :class:`~.core.LearnerCore` from the node's parameter values, its store replayed.

    Parameters
    ----------
    values : mapping of str to value
        ``mdp``, ``solver_process`` and every name of :data:`~.parameters.CONFIG_PARAMETERS`.
    on_checkpoint : callable, optional
        Receives the checkpointed ``(theta, policy)`` before the store is replayed
        (:meth:`~.core.LearnerCore.reload`).
    store : StoreLocation
        Where the store is (:func:`resolve_store_path` of the ``store_path`` parameter).
    owner : str
        The node's fully qualified name, which the store's lock records.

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
    signatures = signature_policy(values.get("keyring", ""), bool(values.get("require_signed")))
    opened = open_store(store.path, mdp, owner) if store.path is not None else None
    try:
        solver = make_backend(mdp, bool(values["solver_process"]))
    except StartupError:
        if opened is not None:
            opened.close()
        raise
    core = LearnerCore(
        mdp, config, store=opened, mdp_spec=spec, solver=solver, signatures=signatures
    )
    if opened is None:
        return core, None
    try:
        report = core.reload(on_checkpoint)
    except StoreError as exc:
        core.close()
        raise StartupError(f"cannot read the feedback store: {exc}") from None
    return core, report
