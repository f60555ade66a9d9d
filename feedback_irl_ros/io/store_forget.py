"""Forgetting stored items: which ones a request selects, the tombstoning SQL, and its records.

A forget marks items ``forgotten`` (a tombstone naming the ``forgets`` row) instead of
deleting them, so the store remembers who forgot what, when and why, and a replayed id
stays a duplicate; :func:`purge_rows` erases what tombstoned items said, for privacy.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "ForgetOutcome",
    "ForgetRecord",
    "Selection",
    "apply_forget",
    "forget_records",
    "purge_rows",
]

#: Ids bound per SQL statement when selecting items by id (SQLite's default limit is 32,766).
_ID_CHUNK = 500


@dataclass(frozen=True)
class Selection:
    """Which stored items a forget request means: every given criterion must hold (AND).

    Attributes
    ----------
    ids : tuple of str or None
        Item ids (``None``: any id).  An id that is not stored selects nothing.
    source : str or None
        The items' ``source`` (``None``: any source).
    since, until : float or None
        Received-time range in seconds since the epoch, ``since <= received < until``
        (``None``: unbounded on that side).
    """

    ids: tuple[str, ...] | None = None
    source: str | None = None
    since: float | None = None
    until: float | None = None

    def __post_init__(self) -> None:
        if self.ids is None and self.source is None and self.since is None and self.until is None:
            raise ValueError(
                "selection: give ids, source, since or until (an empty one would forget all)"
            )
        for name in ("since", "until"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and np.isfinite(value)):
                raise ValueError(f"{name}: must be a finite number of seconds, got {value!r}")
        if self.since is not None and self.until is not None and self.until < self.since:
            raise ValueError(f"until: {self.until} is before since {self.since}")

    def as_json(self) -> dict[str, Any]:
        """The given criteria as a JSON object (what the ``forgets`` table records)."""
        out: dict[str, Any] = {}
        if self.ids is not None:
            out["ids"] = list(self.ids)
        for name in ("source", "since", "until"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    def mask(
        self,
        ids: Sequence[str | None],
        sources: Sequence[str | None],
        received_ns: np.ndarray | None = None,
    ) -> np.ndarray:
        """Which of the items described by these lists it selects (for sets held outside a store).

        Raises
        ------
        ValueError
            A time range, and no receive times.
        """
        out = np.ones(len(ids), dtype=bool)
        if self.ids is not None:
            wanted = set(self.ids)
            out &= np.fromiter((x in wanted for x in ids), bool, len(ids))
        if self.source is not None:
            out &= np.fromiter((x == self.source for x in sources), bool, len(sources))
        if self.since is not None or self.until is not None:
            if received_ns is None:
                raise ValueError("since, until: the receive times of these items are not known")
            t = np.asarray(received_ns, dtype=np.int64)
            if self.since is not None:
                out &= t >= int(np.ceil(self.since * 1e9))
            if self.until is not None:
                out &= t < int(np.ceil(self.until * 1e9))
        return out

    def sql_where(self) -> tuple[str, list[Any]]:
        """SQL conditions on ``items`` besides the ids, and their parameters.

        The index of ``source`` serves a selection by source alone: with ids or a time
        range beside it, ``+source`` keeps SQLite (which has no statistics to tell a source
        of a million items from one of ten) on the index of those, as before the source
        had one.
        """
        terms: list[str] = ["forgotten IS NULL"]
        params: list[Any] = []
        if self.source is not None:
            narrower = self.ids is not None or self.since is not None or self.until is not None
            terms.append("+source = ?" if narrower else "source = ?")
            params.append(self.source)
        if self.since is not None:
            terms.append("received_ns >= ?")
            params.append(int(np.ceil(self.since * 1e9)))
        if self.until is not None:
            terms.append("received_ns < ?")
            params.append(int(np.ceil(self.until * 1e9)))
        return " AND ".join(terms), params


@dataclass(frozen=True)
class ForgetOutcome:
    """What one :meth:`~feedback_irl_ros.io.store.FeedbackStore.forget` did.

    Attributes
    ----------
    forget_id : int
        The ``forgets`` row (the earlier one when ``repeated``).
    counts : dict of str to int
        Items tombstoned per kind.
    seqs : ndarray of int64
        Their store positions, ascending (empty when ``repeated``).
    repeated : bool
        The ``request_id`` had been applied before: nothing changed now.
    applied_ns : int
        When the forget was applied (ns since the epoch).
    """

    forget_id: int
    counts: dict[str, int]
    seqs: np.ndarray
    repeated: bool = False
    applied_ns: int = 0

    @property
    def total(self) -> int:
        """Items tombstoned."""
        return sum(self.counts.values())


@dataclass(frozen=True)
class ForgetRecord:
    """One row of the ``forgets`` table: who forgot what, when and why."""

    forget_id: int
    request_id: str | None
    applied_ns: int
    requested_by: str | None
    reason: str | None
    selection: dict[str, Any]
    counts: dict[str, int]
    purged_ns: int | None


def apply_forget(
    conn: sqlite3.Connection,
    selection: Selection,
    *,
    reason: str | None,
    requested_by: str | None,
    request_id: str | None,
    applied_ns: int,
    purge: bool,
) -> ForgetOutcome:
    """Tombstone what ``selection`` names and record the request, inside the caller's transaction.

    A ``request_id`` applied before changes nothing (the outcome is ``repeated``).
    A checkpoint that covers a tombstoned item is dropped: its state includes it.
    """
    if request_id is not None:
        row = conn.execute(
            "SELECT id, counts, applied_ns FROM forgets WHERE request_id = ?", (request_id,)
        ).fetchone()
        if row is not None:
            return ForgetOutcome(
                int(row[0]), json.loads(row[1]), np.zeros(0, np.int64), True, int(row[2])
            )
    cur = conn.execute(
        "INSERT INTO forgets(request_id, applied_ns, requested_by, reason, selection, counts) "
        "VALUES (?, ?, ?, ?, ?, '{}')",
        (
            request_id,
            applied_ns,
            requested_by,
            reason,
            json.dumps(selection.as_json(), sort_keys=True),
        ),
    )
    forget_id = int(cur.lastrowid or 0)
    where, params = selection.sql_where()
    picked: list[tuple[int, str]] = []
    statement = f"UPDATE items SET forgotten = ? WHERE {where}"
    if selection.ids is None:
        picked += conn.execute(statement + " RETURNING seq, kind", [forget_id, *params]).fetchall()
    else:
        ids = list(dict.fromkeys(selection.ids))
        for start in range(0, len(ids), _ID_CHUNK):
            part = ids[start : start + _ID_CHUNK]
            marks = ",".join("?" * len(part))
            picked += conn.execute(
                statement + f" AND item_id IN ({marks}) RETURNING seq, kind",
                [forget_id, *params, *part],
            ).fetchall()
    counts: dict[str, int] = {}
    for _, kind in picked:
        counts[kind] = counts.get(kind, 0) + 1
    conn.execute(
        "UPDATE forgets SET counts = ? WHERE id = ?",
        (json.dumps(counts, sort_keys=True), forget_id),
    )
    seqs = np.sort(np.fromiter((q for q, _ in picked), np.int64, len(picked)))
    if seqs.size:
        conn.execute("DELETE FROM checkpoint WHERE upto_seq >= ?", (int(seqs[0]),))
    if purge:
        purge_rows(conn, forget_id)
    return ForgetOutcome(forget_id, counts, seqs, False, applied_ns)


def purge_rows(conn: sqlite3.Connection, forget_id: int | None) -> int:
    """Blank the payload, row and source of tombstoned items (of one forget, or all); the count."""
    condition = "forgotten IS NOT NULL" if forget_id is None else "forgotten = ?"
    args: tuple = () if forget_id is None else (forget_id,)
    cur = conn.execute(
        f"UPDATE items SET payload = '', reduced = NULL, source = NULL WHERE {condition} "
        "AND payload != ''",
        args,
    )
    conn.execute(
        "UPDATE forgets SET purged_ns = ? WHERE purged_ns IS NULL"
        + ("" if forget_id is None else " AND id = ?"),
        (time.time_ns(), *args),
    )
    return int(cur.rowcount)


def forget_records(conn: sqlite3.Connection) -> list[ForgetRecord]:
    """Every row of the ``forgets`` table, oldest first."""
    rows = conn.execute(
        "SELECT id, request_id, applied_ns, requested_by, reason, selection, counts, purged_ns "
        "FROM forgets ORDER BY id"
    ).fetchall()
    return [
        ForgetRecord(
            int(r[0]), r[1], int(r[2]), r[3], r[4], json.loads(r[5]), json.loads(r[6]), r[7]
        )
        for r in rows
    ]
