"""The results the learner hands out: rejections, ingest, slice and reload reports.

Small frozen dataclasses, so that the ROS node, the tests and the benchmarks read
the same fields.  :func:`publishable` is the publication rule: weights and policy
are published after every solver slice that converged (the likelihood model's
warm chain too, while a cold restart runs beside it), or that was cut by the
time budget after at least one iteration (the iterate is the solver's current
best estimate and already includes all feedback of the snapshot), and only when
every value is finite.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.solvers import SolveResult, SolveStatus

if TYPE_CHECKING:
    from ..io.forget import ForgetRequest

__all__ = [
    "REJECTED_PREVIEW_CHARS",
    "ForgetReport",
    "IngestReport",
    "Rejection",
    "ReloadReport",
    "SliceOutcome",
    "publishable",
]

#: Characters of a rejected message copied into ``feedback/rejected``.
REJECTED_PREVIEW_CHARS = 256


def _peek_id(text: str) -> str | None:
    """The ``id`` of a rejected message when it can still be read (for the rejection report)."""
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):
        return None
    if isinstance(obj, dict) and isinstance(obj.get("id"), str):
        return obj["id"][:128]
    return None


@dataclass(frozen=True)
class Rejection:
    """A message that was not accepted.

    Attributes
    ----------
    kind : str
        Feedback kind (from the topic).
    field : str
        Where the problem is (``"preferred.states[3]"``, ``"(root)"``, ``"(store)"``).
    reason : str
        Why, for the operator.
    item_id : str or None
        The message's ``id`` if it could be read.
    preview : str
        The first :data:`REJECTED_PREVIEW_CHARS` characters of the input.
    size : int
        Length of the input in characters.
    """

    kind: str
    field: str
    reason: str
    item_id: str | None
    preview: str
    size: int

    @classmethod
    def of(
        cls, kind: str, text: str, field_name: str, reason: str, item_id: str | None = None
    ) -> Rejection:
        """Build a rejection of ``text``, reading its id if not given."""
        preview = (
            text
            if len(text) <= REJECTED_PREVIEW_CHARS
            else text[: REJECTED_PREVIEW_CHARS - 3] + "..."
        )
        return cls(
            kind,
            field_name,
            reason,
            item_id if item_id is not None else _peek_id(text),
            preview,
            len(text),
        )

    def as_dict(self, topic: str) -> dict[str, Any]:
        """The ``feedback/rejected`` JSON object."""
        return {
            "topic": topic,
            "kind": self.kind,
            "id": self.item_id,
            "field": self.field,
            "reason": self.reason,
            "input": self.preview,
            "input_chars": self.size,
            "stamp": time.time(),
        }


@dataclass(frozen=True)
class IngestReport:
    """Outcome of :meth:`LearnerCore.ingest` for one burst of one kind.

    Attributes
    ----------
    accepted : int
        Items now durable (if there is a store) and part of the feedback set.
    duplicates : int
        Valid messages whose ``id`` was already accepted (ignored).
    rejections : list of Rejection
    """

    accepted: int
    duplicates: int
    rejections: list[Rejection]


@dataclass(frozen=True)
class SliceOutcome:
    """Outcome of one solver slice (:meth:`LearnerCore.solve_step`).

    Attributes
    ----------
    result : SolveResult or None
        None when the solver raised.
    publish : bool
        Whether ``theta`` and ``policy`` are new outputs to publish (finite, see module docstring).
    theta : (K,) ndarray or None
    policy : (T, S, A) ndarray or None
    n_items : int
        Feedback items in the solved snapshot.
    error : str or None
        Why the slice failed, or None.
    summary : str
        One line for logs and the ``~/solve_now`` reply.
    """

    result: SolveResult | None
    publish: bool
    theta: np.ndarray | None
    policy: np.ndarray | None
    n_items: int
    error: str | None
    summary: str

    @property
    def converged(self) -> bool:
        """Whether the slice converged."""
        return self.result is not None and self.result.success and self.error is None


@dataclass(frozen=True)
class ReloadReport:
    """What :meth:`LearnerCore.reload` found in the store.

    Attributes
    ----------
    items : int
        Stored items replayed into the feedback set.
    skipped : int
        Stored items that no longer parse (reported, not learned from).
    seconds : float
    checkpoint : str
        ``"none"``, ``"loaded"`` (first solve is warm) or why it was ignored.
    counts : dict of str to int
    """

    items: int
    skipped: int
    seconds: float
    checkpoint: str
    counts: dict[str, int]


@dataclass(frozen=True)
class ForgetReport:
    """What :meth:`LearnerCore.forget` did with one request (published on ``feedback/forget/result``).

    Attributes
    ----------
    counts : dict of str to int
        Items forgotten per kind (none when ``repeated`` or on an error).
    request : dict
        The request as JSON (:meth:`~feedback_irl_ros.io.forget.ForgetRequest.as_json`).
    forget_id : int or None
        Its row in the store's ``forgets`` table (None without a store, or on an error).
    repeated : bool
        Its ``id`` had been applied before: nothing changed.
    error : str or None
        Why nothing was forgotten (a bad request, a store failure).
    stamp : float
        When it was handled (seconds since the epoch).
    seconds : float
        How long the store and the feedback set took.
    """

    counts: dict[str, int]
    request: dict[str, Any]
    forget_id: int | None
    repeated: bool
    error: str | None
    stamp: float
    seconds: float

    @classmethod
    def of(
        cls,
        request: ForgetRequest,
        counts: Mapping[str, int],
        forget_id: int | None,
        repeated: bool,
        error: str | None,
        stamp: float,
        seconds: float,
    ) -> ForgetReport:
        """The report of ``request``; kinds of which nothing was forgotten are left out."""
        return cls(
            {k: int(v) for k, v in counts.items() if v},
            request.as_json(),
            forget_id,
            repeated,
            error,
            stamp,
            seconds,
        )

    @property
    def total(self) -> int:
        """Items forgotten."""
        return sum(self.counts.values())

    def as_json(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "forgotten": self.total,
            "counts": dict(self.counts),
            "request": self.request,
            "forget_id": self.forget_id,
            "repeated": self.repeated,
            "error": self.error,
            "stamp": self.stamp,
            "seconds": round(self.seconds, 6),
        }


def publishable(result: SolveResult) -> bool:
    """Whether a slice's weights are new outputs: converged, or progressed, and finite (module docstring)."""
    if result.status in (SolveStatus.INFEASIBLE, SolveStatus.NUMERICAL_ERROR):
        return False
    # a warm chain that has converged while a cold restart runs beside it is a solution too (after a
    # forget it may take no step at all: the old optimum is the new one within the tolerance)
    done = result.success or result.chain_converged
    return bool((done or result.iterations > 0) and np.all(np.isfinite(result.theta)))
