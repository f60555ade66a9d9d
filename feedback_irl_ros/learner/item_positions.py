"""Where each accepted item is kept: its store position and receive time, per kind, in feedback order.

A forget request selects items in the store by position (or, without a store, by
receive time); these columns map the selection to the feedback set's rows.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..core.buffers import GrowableArray
from ..core.feedback import KINDS, FeedbackSet
from ..io.store import Selection

__all__ = ["ItemPositions"]


class ItemPositions:
    """Per kind, each item's store ``seq`` and receive time (ns), row for row with the feedback set."""

    def __init__(self) -> None:
        self._seqs = {k: GrowableArray(np.int64) for k in KINDS}
        self._received = {k: GrowableArray(np.int64) for k in KINDS}

    def extend(self, kind: str, seqs: np.ndarray, received_ns: np.ndarray | None = None) -> None:
        """Append rows of ``kind`` (receive time 0 when not known, e.g. after a reload)."""
        seqs = np.asarray(seqs, dtype=np.int64)
        self._seqs[kind].extend(seqs)
        self._received[kind].extend(
            np.zeros(seqs.size, np.int64)
            if received_ns is None
            else np.asarray(received_ns, dtype=np.int64)
        )

    def received(self, kind: str) -> np.ndarray:
        """The receive times of the rows of ``kind`` (a view)."""
        return self._received[kind].view

    def rows_of(self, seqs: np.ndarray) -> dict[str, np.ndarray]:
        """The rows, per kind, of the items at store positions ``seqs`` (ascending)."""
        out: dict[str, np.ndarray] = {}
        for kind in KINDS:
            held = self._seqs[kind].view
            at = np.searchsorted(held, seqs)
            at = at[at < held.size]
            out[kind] = np.unique(at[np.isin(held[at], seqs)])
        return out

    def select(self, selection: Selection, feedback: FeedbackSet) -> dict[str, np.ndarray]:
        """The rows, per kind, of the items of ``feedback`` that ``selection`` names (no store).

        Raises
        ------
        ValueError
            A time range on rows whose receive times are not known.
        """
        return {
            kind: np.flatnonzero(
                selection.mask(feedback.ids[kind], feedback.sources[kind], self.received(kind))
            )
            for kind in KINDS
        }

    def delete(self, removed: Mapping[str, np.ndarray]) -> None:
        """Drop the given rows per kind, as the feedback set's compaction does."""
        for kind, rows in removed.items():
            for column in (self._seqs, self._received):
                kept = np.delete(column[kind].view, rows)
                column[kind].clear()
                column[kind].extend(kept)
