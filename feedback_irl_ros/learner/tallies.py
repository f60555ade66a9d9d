"""The learner's running counts of what ingestion and forgetting did, as the status reports them."""

from __future__ import annotations

import collections
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from ..core.feedback import KINDS

__all__ = ["ForgetTally", "IngestTally", "RecentCounts"]


class RecentCounts:
    """Counts per wall-clock second over the last minute (the recent-rejection rate)."""

    #: Seconds of history kept.
    WINDOW = 60

    def __init__(self) -> None:
        self._buckets: collections.deque[list[int]] = collections.deque()  # [second, count]

    def add(self, n: int, now: float) -> None:
        """Count ``n`` events at ``now``."""
        second = int(now)
        buckets = self._buckets
        if buckets and buckets[-1][0] == second:
            buckets[-1][1] += n
        else:
            buckets.append([second, n])
            while buckets and buckets[0][0] < second - self.WINDOW:
                buckets.popleft()

    def since(self, start: float) -> int:
        """Events counted at or after second ``int(start)``."""
        first = int(start)
        return sum(n for second, n in self._buckets if second >= first)


@dataclass
class IngestTally:
    """Bursts, duplicates, rejections and signature verdicts since the learner started."""

    rejected: dict[str, int] = field(default_factory=lambda: {k: 0 for k in KINDS})
    duplicates: int = 0
    batches: int = 0
    largest_batch: int = 0
    signing: dict[str, int] = field(
        default_factory=lambda: {"verified": 0, "unsigned": 0, "unchecked": 0, "rejected": 0}
    )
    recent_rejections: RecentCounts = field(default_factory=RecentCounts)

    def burst(self, size: int, duplicates: int, verdicts: Mapping[str, int]) -> None:
        """Count one ingested burst of ``size`` messages."""
        self.duplicates += duplicates
        for verdict, n in verdicts.items():
            self.signing[verdict] += n
        self.batches += 1
        self.largest_batch = max(self.largest_batch, size)

    def reject(self, kind: str, n: int, now: float) -> None:
        """Count ``n`` rejected messages of ``kind`` at ``now``."""
        self.rejected[kind] += n
        self.recent_rejections.add(n, now)

    def as_json(self, signing: Mapping[str, Any]) -> dict[str, Any]:
        """The status's counts of messages; ``signing`` describes the signature policy."""
        return {
            "rejected": sum(self.rejected.values()),
            "rejected_by_kind": dict(self.rejected),
            "duplicates": self.duplicates,
            "signing": {**signing, **self.signing},
        }

    def bursts_json(self) -> dict[str, int]:
        """The status's ``ingest``: bursts taken, and the largest."""
        return {"batches": self.batches, "largest_batch": self.largest_batch}


@dataclass
class ForgetTally:
    """Forget requests handled, items forgotten per kind, and the last request's report."""

    requests: int = 0
    counts: dict[str, int] = field(default_factory=lambda: {k: 0 for k in KINDS})
    last: dict[str, Any] | None = None

    def request(self, forgotten: Iterable[tuple[str, int]], report: dict[str, Any]) -> None:
        """Count one handled request that forgot ``(kind, n)`` items."""
        for kind, n in forgotten:
            self.counts[kind] = self.counts.get(kind, 0) + int(n)
        self.requests += 1
        self.last = report

    def as_json(self) -> dict[str, Any]:
        """The status's ``forgotten`` section."""
        return {"requests": self.requests, "counts": dict(self.counts), "last": self.last}
