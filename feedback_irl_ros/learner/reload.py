"""Restart: replay the feedback store into a fresh feedback set, and vet the solver checkpoint.

Items stored with their constraint row (every item this version accepts) are
decoded and appended in bulk; older items, and any whose row does not decode or
check, are parsed again from their payload (an item that no longer parses is
skipped and counted).  A checkpoint is used only if the items up to its
``upto_seq`` rebuild exactly the per-kind counts it was saved with, so that its
multipliers line up with the feedback rows (:func:`checkpoint_state`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.feedback import KINDS, FeedbackError, FeedbackItem, FeedbackSet, SparseCounts
from ..core.maxent import policy_for_reward
from ..core.mdp import MDP
from ..core.solvers import SolverState
from ..io.messages import MessageError, parse_stored_message
from ..io.reduced import STEPS_MARKER, decode_rows, encode_item, steps_item
from ..io.store import FeedbackStore, StoreError
from .worker import ROWS_ATTRIBUTE

__all__ = [
    "StoreReplay",
    "checkpoint_state",
    "load_checkpoint",
    "preview_checkpoint",
    "replay_store",
]

#: Stored constraint rows decoded and appended per bulk call on reload.
_RELOAD_BATCH = 50_000
#: Stored items were validated when accepted; on reload only structural checks matter,
#: so ratings are not re-checked against a (possibly lowered) ``max_stars``.
_RELOAD_MAX_STARS = 2**31 - 1

#: A stored checkpoint: solver-state arrays, metadata and the store ``seq`` it covers.
Checkpoint = tuple[Mapping[str, np.ndarray], Mapping[str, Any], int]


@dataclass
class StoreReplay:
    """What :func:`replay_store` added to the feedback set.

    Attributes
    ----------
    items : int
        Stored items replayed.
    skipped : int
        Stored items that no longer parse (or of a kind this version does not know).
    skipped_upto : int
        Those of them at or before the checkpoint's ``upto_seq``.
    counts_at_upto : dict of str to int, or None
        Per-kind counts right after the item ``upto_seq`` (None when it was not met).
    last_seq : int
        The store's last ``seq``.
    seqs : dict of str to list of int
        The store position of every item appended, per kind in feedback order (a forget maps
        the store's positions to rows with it).
    errors : list of (str, str)
        ``(where, message)`` of write-backs that failed (only the next restart's speed is at stake).
    """

    items: int = 0
    skipped: int = 0
    skipped_upto: int = 0
    counts_at_upto: dict[str, int] | None = None
    last_seq: int = 0
    errors: list[tuple[str, str]] = field(default_factory=list)
    seqs: dict[str, list[int]] = field(default_factory=dict)


def load_checkpoint(store: FeedbackStore) -> tuple[Checkpoint | None, str]:
    """The store's checkpoint and a note: ``"none"``, ``"pending"`` (to be vetted) or why it is ignored."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checkpoint = store.load_checkpoint()
    note = "none" if checkpoint is None else "pending"
    if caught:
        note = "ignored: " + "; ".join(str(w.message) for w in caught)
    return checkpoint, note


def replay_store(
    store: FeedbackStore,
    feedback: FeedbackSet,
    mdp: MDP,
    seen: set[str],
    upto: int,
    last_seq: int = 0,
) -> StoreReplay:
    """Append every stored item that counts to ``feedback`` in store order, and every stored id
    (forgotten ones too: a replay of one is a duplicate) to ``seen``.

    Parameters
    ----------
    store : FeedbackStore
    feedback : FeedbackSet
        Empty, for ``mdp``; the caller holds whatever lock guards it.
    mdp : MDP
    seen : set of str
        Ids already accepted (filled in).
    upto : int
        The checkpoint's ``upto_seq`` (-1: none): the counts right after it are recorded.
    last_seq : int
        The caller's last ``seq`` so far.

    Returns
    -------
    StoreReplay
    """
    counts_at_upto: dict[str, int] | None = {k: 0 for k in KINDS} if upto == 0 else None
    skipped = skipped_upto = 0
    items = 0
    # items with a stored constraint row are decoded and appended in bulk, per kind (rows are
    # ordered within a kind only); an item without one, or whose row does not decode, is parsed
    # from its payload after the pending rows of its kind
    pending: dict[str, list] = {k: [] for k in KINDS}  # (seq, kind, item_id, reduced, source) rows
    backfill: list[tuple[int, bytes]] = []
    upgrade: list[tuple[int, bytes]] = []
    old_demonstrations = store.upgraded_from is not None and store.upgraded_from < 3
    stored = store.counts_by_kind()
    reserved: set[str] = set()
    seqs: dict[str, list[int]] = {k: [] for k in KINDS}
    seen.update(store.forgotten_ids())

    def reserve(kind: str, n_rows: int, nnz: int) -> None:
        """Room for twice the stored rows of ``kind`` (entries per row from the first chunk): the buffers
        do not double while reloading, nor soon after (a doubling holds the old and the new buffer at
        once; capacity never written is not resident)."""
        if kind in reserved or kind not in ROWS_ATTRIBUTE or not n_rows:
            return
        reserved.add(kind)
        rows = getattr(feedback, ROWS_ATTRIBUTE[kind])
        left = max(int(stored.get(kind, 0)) - rows.n_rows, n_rows)
        rows.reserve(2 * left, math.ceil(2.0 * left * nnz / n_rows) + 1024)

    def flush(kind: str) -> None:
        """Add the pending rows of one kind in order: runs with stored rows in bulk, the rest parsed."""
        nonlocal items
        batch = pending[kind]
        pending[kind] = []
        i = 0
        # a demonstration stored before version 3 kept its feature count where its steps now are
        usable = not (kind == "demonstration" and old_demonstrations)
        while i < len(batch):
            has_row = usable and batch[i][3] is not None
            j = i
            while j < len(batch) and (usable and batch[j][3] is not None) == has_row:
                j += 1
            run = batch[i:j]
            i = j
            if has_row:
                ok, indptr, indices, data, values = decode_rows([row[3] for row in run])
                if ok.all():
                    reserve(kind, len(run), int(indices.size))
                    try:
                        if kind == "demonstration":
                            add_demonstrations(run, indptr, indices, data, values)
                        else:
                            feedback.add_reduced(
                                kind,
                                indptr,
                                indices,
                                data,
                                values,
                                [r[2] for r in run],
                                [r[4] for r in run],
                            )
                        items += len(run)
                        seqs[kind].extend(row[0] for row in run)
                        continue
                    except FeedbackError:
                        pass
            parse_run(run)  # no row, or something did not decode or check: from the payloads

    def add_demonstrations(
        run: list,
        indptr: np.ndarray,
        indices: np.ndarray,
        data: np.ndarray,
        values: np.ndarray,
    ) -> None:
        """Demonstration rows: steps (:data:`STEPS_MARKER`) or feature counts; all of them or none."""
        rebuilt = []
        for n, row in enumerate(run):
            a, b = indptr[n], indptr[n + 1]
            if values[n] == STEPS_MARKER:
                rebuilt.append(steps_item(mdp, indices[a:b], data[a:b], row[2], row[4]))
            else:
                rebuilt.append(
                    FeedbackItem(
                        "demonstration",
                        (SparseCounts(indices[a:b], data[a:b]),),
                        None,
                        row[2],
                        row[4],
                    )
                )
        probe = FeedbackSet(mdp.n_features)
        probe.extend(rebuilt)  # raises FeedbackError before anything is added to the real set
        feedback.extend(rebuilt)

    def parse_run(run: list) -> None:
        nonlocal items, skipped, skipped_upto
        texts = store.payloads([row[0] for row in run])
        for seq, kind, _, reduced, _source in run:
            try:
                payload = texts.get(seq)
                if payload is None:
                    raise MessageError("(root)", f"stored item {seq} vanished")
                parsed = parse_stored_message(kind, payload, mdp, max_stars=_RELOAD_MAX_STARS)
                feedback.add(parsed.item)
                items += 1
                seqs[kind].append(seq)
                if reduced is None:  # from before schema 2: store its row for the next restart
                    backfill.append((seq, encode_item(parsed.item)))
                elif (
                    kind == "demonstration" and old_demonstrations
                ):  # its steps, instead of its count
                    upgrade.append((seq, encode_item(parsed.item)))
            except (MessageError, FeedbackError):
                skipped += 1
                skipped_upto += seq <= upto

    for row in store.iter_rows():
        seq, kind, item_id, reduced, _ = row
        if counts_at_upto is None and 0 < upto < seq:
            # the checkpoint's last item was forgotten since: its counts are those before this one
            for k in KINDS:
                flush(k)
            counts_at_upto = feedback.counts_by_kind()
        if item_id is not None:
            seen.add(item_id)
        if kind in pending:
            rows_of_kind = pending[kind]
            rows_of_kind.append(row)
            if len(rows_of_kind) >= _RELOAD_BATCH:
                flush(kind)
        else:  # not a feedback kind this version knows
            skipped += 1
            skipped_upto += seq <= upto
        if seq == upto:
            for k in KINDS:
                flush(k)
            counts_at_upto = feedback.counts_by_kind()
        last_seq = seq
    for k in KINDS:
        flush(k)
    if counts_at_upto is None and 0 < upto <= store.last_seq:
        counts_at_upto = feedback.counts_by_kind()  # items after the checkpoint were all forgotten
    errors: list[tuple[str, str]] = []
    if backfill:
        try:
            store.fill_reduced(backfill)
        except StoreError as exc:  # only the next restart's speed is at stake
            errors.append(
                (
                    "store",
                    f"could not store the constraint rows of {len(backfill)} old items: {exc}",
                )
            )
    if upgrade:
        try:
            store.replace_reduced(upgrade)
        except StoreError as exc:
            errors.append(
                ("store", f"could not store the steps of {len(upgrade)} old demonstrations: {exc}")
            )
    return StoreReplay(
        items, skipped, skipped_upto, counts_at_upto, max(last_seq, store.last_seq), errors, seqs
    )


def preview_checkpoint(
    arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], mdp: MDP, model: str
) -> tuple[np.ndarray, int, np.ndarray] | None:
    """``(theta, items, policy)`` of a checkpoint to publish before the store is replayed, or None.

    The checks that need no replay (a readable state of this model, a finite ``theta`` of
    the MDP's K, a finite policy); whether the solver may warm-start from it is decided
    after the replay (:func:`checkpoint_state`).  Those weights were the learner's last
    published ones, for ``items`` items (the checkpoint's counts), whatever the replay finds.
    """
    state = _usable_state(arrays, mdp.n_features, model)
    if isinstance(state, str):
        return None
    try:
        items = int(sum(int(v) for v in dict(meta.get("counts", {})).values()))
    except (ValueError, TypeError, AttributeError):
        return None
    policy = policy_for_reward(mdp, state.theta)
    if not np.all(np.isfinite(policy)):
        return None
    return state.theta.copy(), items, policy


def checkpoint_state(
    arrays: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    counts_at_upto: dict[str, int] | None,
    skipped_upto: int,
    n_features: int,
    model: str,
) -> SolverState | str:
    """The checkpoint's solver state if it lines up with the replayed feedback, else why it is ignored.

    Parameters
    ----------
    arrays, meta : mapping
        As saved by the learner (``SolverState.to_arrays()`` and its metadata, ``meta["counts"]``).
    counts_at_upto : dict of str to int, or None
        :attr:`StoreReplay.counts_at_upto`.
    skipped_upto : int
        :attr:`StoreReplay.skipped_upto`: stored items before it that no longer parse.
    n_features : int
        The world model's K.
    model : str
        The learning model the learner runs now.
    """
    if skipped_upto:
        return f"ignored: {skipped_upto} stored items before it no longer parse"
    if counts_at_upto is None or dict(meta.get("counts", {})) != counts_at_upto:
        return (
            f"ignored: it was saved for counts {meta.get('counts')}, the store rebuilds "
            f"{counts_at_upto}"
        )
    return _usable_state(arrays, n_features, model)


def _usable_state(
    arrays: Mapping[str, np.ndarray], n_features: int, model: str
) -> SolverState | str:
    """The checks of a checkpoint that need no replay: a readable state of ``model`` with a finite
    ``theta`` of ``n_features``; else why it is ignored."""
    try:
        state = SolverState.from_arrays(dict(arrays))
    except (KeyError, ValueError, TypeError) as exc:
        return f"ignored: unreadable solver state ({exc})"
    if state.theta.shape != (n_features,) or not np.all(np.isfinite(state.theta)):
        return f"ignored: theta of shape {state.theta.shape} does not fit K = {n_features}"
    if state.model != model:
        return f"ignored: it was saved by the {state.model} model, the learner runs the {model}"
    return state
