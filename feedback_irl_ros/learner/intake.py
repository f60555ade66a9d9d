"""The stages of ingestion that hold no learner state: parse and check, then commit to the store.

:class:`MessageIntake` turns a burst of JSON texts into parsed messages and
rejections.  :class:`~.core.LearnerCore` runs it outside its lock: Ed25519
verification releases the GIL (``cryptography``'s Rust binding), and the
signatures of a burst are checked in worker threads while this thread parses the
next messages.  :func:`commit_burst` then stores the fresh messages of a burst in
one transaction, under the learner's lock, before any of them counts.
"""

from __future__ import annotations

import collections
import os
from collections.abc import Container, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

from ..core.mdp import MDP
from ..io.messages import MessageError, ParsedMessage, parse_message
from ..io.reduced import encode_item
from ..io.signing import SignaturePolicy
from ..io.store import FeedbackStore, StoreError
from .reports import Rejection

__all__ = ["CommitResult", "IntakeResult", "MessageIntake", "commit_burst", "unseen"]

#: Messages whose signatures one verification task checks (amortises the hand-over to a worker thread).
_VERIFY_CHUNK = 64


def _verify_workers() -> int:
    """Signature verification threads: one per core beside the ingesting one, 1 to 4."""
    return max(1, min(4, (os.cpu_count() or 2) - 1))


@dataclass
class IntakeResult:
    """What a burst became.

    Attributes
    ----------
    valid : list of (ParsedMessage, str, int)
        The parsed messages whose signatures pass, with their text and receive time, in
        arrival order.
    rejected : dict of int to Rejection
        The others, by arrival index.
    verdicts : Counter
        Signature verdicts (``verified``, ``unsigned``, ``unchecked``, ``rejected``).
    """

    valid: list[tuple[ParsedMessage, str, int]] = field(default_factory=list)
    rejected: dict[int, Rejection] = field(default_factory=dict)
    verdicts: collections.Counter[str] = field(default_factory=collections.Counter)


class MessageIntake:
    """Parse and signature-check bursts of messages for one MDP.

    Parameters
    ----------
    mdp : MDP
        What a message's states, actions and features must fit.
    signatures : SignaturePolicy
        Which signatures a message must carry; a pool of verification threads is
        started only when it verifies any.
    """

    def __init__(self, mdp: MDP, signatures: SignaturePolicy) -> None:
        self.mdp = mdp
        self.signatures = signatures
        self._pool = (
            ThreadPoolExecutor(_verify_workers(), thread_name_prefix="verify")
            if signatures.verifies
            else None
        )

    def check(
        self, kind: str, messages: Sequence[tuple[str, int]], max_stars: int
    ) -> IntakeResult:
        """Parse ``(text, received_ns)`` messages of one kind and check their signatures."""
        out = IntakeResult()
        chunks: list[tuple[list[tuple[int, ParsedMessage, str, int]], Future]] = []
        chunk: list[tuple[int, ParsedMessage, str, int]] = []
        for index, (text, received_ns) in enumerate(messages):
            try:
                parsed = parse_message(kind, text, self.mdp, max_stars=max_stars)
            except MessageError as exc:
                out.rejected[index] = Rejection.of(kind, text, exc.field, exc.reason)
                continue
            chunk.append((index, parsed, text, int(received_ns)))
            if len(chunk) == _VERIFY_CHUNK:
                chunks.append((chunk, self._verdicts(kind, chunk)))
                chunk = []
        if chunk:
            chunks.append((chunk, self._verdicts(kind, chunk)))
        for entries, future in chunks:
            for (index, parsed, text, ns), verdict in zip(entries, future.result()):
                if isinstance(verdict, MessageError):
                    out.verdicts["rejected"] += 1
                    out.rejected[index] = Rejection.of(
                        kind, text, verdict.field, verdict.reason, parsed.item_id
                    )
                else:
                    out.verdicts[verdict] += 1
                    out.valid.append((parsed, text, ns))
        return out

    def _verdicts(self, kind: str, chunk: list[tuple[int, ParsedMessage, str, int]]) -> Future:
        """The signature verdicts of a chunk: in the verification pool (a keyring is set), else now."""
        parsed = [entry[1] for entry in chunk]
        if self._pool is not None:
            return self._pool.submit(self.signatures.check_all, kind, parsed)
        done: Future = Future()
        done.set_result(self.signatures.check_all(kind, parsed))
        return done

    def close(self) -> None:
        """Stop the verification threads (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)


@dataclass
class CommitResult:
    """What the store kept of a burst.

    Attributes
    ----------
    kept : list of (ParsedMessage, str, int)
        The messages stored now, in order.
    seqs : list of int
        Their store positions.
    duplicates : int
        Messages whose id the store held already (another writer; idempotent).
    rejections : list of Rejection
        Every message of the burst when the store failed (field ``"(store)"``), else none.
    error : str or None
        The store's failure, for the learner's ``last_error``.
    """

    kept: list[tuple[ParsedMessage, str, int]]
    seqs: list[int]
    duplicates: int = 0
    rejections: list[Rejection] = field(default_factory=list)
    error: str | None = None


def commit_burst(
    store: FeedbackStore, kind: str, fresh: list[tuple[ParsedMessage, str, int]]
) -> CommitResult:
    """Store ``(parsed, text, received_ns)`` messages of ``kind`` in one transaction (all or none)."""
    try:
        seqs = store.append_many(
            [
                (kind, text, parsed.item_id, ns, encode_item(parsed.item), parsed.source)
                for parsed, text, ns in fresh
            ]
        )
    except (StoreError, ValueError, TypeError) as exc:
        reason = f"not stored, please re-send: {exc}"
        return CommitResult(
            [],
            [],
            0,
            [
                Rejection.of(kind, text, "(store)", reason, parsed.item_id)
                for parsed, text, _ in fresh
            ],
            f"append failed, {len(fresh)} {kind} messages not accepted: {exc}",
        )
    out = CommitResult([], [])
    for entry, seq in zip(fresh, seqs):
        if seq is None:
            out.duplicates += 1
        else:
            out.kept.append(entry)
            out.seqs.append(seq)
    return out


def unseen(
    valid: list[tuple[ParsedMessage, str, int]], seen: Container[str]
) -> tuple[list[tuple[ParsedMessage, str, int]], int]:
    """The messages whose id is neither in ``seen`` nor earlier in the burst, and how many were not."""
    fresh: list[tuple[ParsedMessage, str, int]] = []
    in_burst: set[str] = set()
    for entry in valid:
        item_id = entry[0].item_id
        if item_id is not None:
            if item_id in seen or item_id in in_burst:
                continue
            in_burst.add(item_id)
        fresh.append(entry)
    return fresh, len(valid) - len(fresh)
