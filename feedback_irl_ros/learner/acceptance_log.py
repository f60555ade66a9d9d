"""When each accepted item arrived, for the status's lag: how long published weights trail feedback.

The history is bounded, so that a learner running for a year holds no more than a
few thousand entries.
"""

from __future__ import annotations

import collections
from typing import Any

__all__ = ["AcceptanceLog"]

#: Acceptance times kept for the lag (older ones are merged, which can only overstate the lag).
_MAX_ACCEPT_LOG = 4096


class AcceptanceLog:
    """``(items accepted in total, when)`` pairs: when the oldest item not yet published arrived."""

    def __init__(self) -> None:
        self._log: collections.deque[tuple[int, float]] = collections.deque()

    def __len__(self) -> int:
        return len(self._log)

    def clear(self) -> None:
        """Forget every entry (a reload or a forget: every item counts as unpublished again)."""
        self._log.clear()

    def note(self, total: int, now: float) -> None:
        """Log that ``total`` items were accepted by ``now`` (a total already logged is skipped)."""
        log = self._log
        if not total or (log and log[-1][0] >= total):
            return
        log.append((total, now))
        if len(log) > _MAX_ACCEPT_LOG:
            # merge neighbours, keeping the older time: the lag can only be overstated
            merged = list(log)
            log.clear()
            log.extend(
                (merged[i + 1][0] if i + 1 < len(merged) else merged[i][0], merged[i][1])
                for i in range(0, len(merged), 2)
            )

    def published(self, n_items: int) -> None:
        """Weights that include the first ``n_items`` items were published."""
        log = self._log
        while log and log[0][0] <= n_items:
            log.popleft()

    def lag(
        self, accepted: int, published_items: int, now: float, threshold: float
    ) -> dict[str, Any]:
        """How far published weights (of ``published_items``) trail ``accepted`` items.

        ``warn`` is set once the oldest unpublished item has waited more than ``threshold`` s.
        """
        items = max(accepted - published_items, 0)
        since = self._log[0][1] if items and self._log else None
        seconds = max(now - since, 0.0) if since is not None else 0.0
        return {
            "items": items,
            "seconds": round(seconds, 3),
            "warn_after_seconds": threshold,
            "warn": bool(items and seconds > threshold),
        }
