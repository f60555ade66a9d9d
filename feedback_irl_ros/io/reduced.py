"""Binary form of an accepted item's constraint row, stored beside its JSON payload.

A restart rebuilds the feedback set from the store.  Parsing a million JSON
payloads again (and re-counting their segments) takes minutes; the row each
item contributes (:func:`feedback_irl_ros.core.feedback.reduced_row`) is a few
numbers, so the store keeps it as a blob and the reload only decodes it.

Layout, little-endian: ``float64 value`` then ``nnz`` x ``float64`` data then
``nnz`` x ``int32`` indices (``nnz`` follows from the length: 8 + 12 nnz bytes).
The floats come first so that blobs joined with 8-byte padding can be decoded
with aligned numpy views in one vectorised pass.  A blob that does not fit this
layout is reported as undecodable, and the caller falls back to the payload.

A demonstration given as states and actions is stored as its *steps* instead of
its feature count (the causal trajectory likelihood needs them): value
:data:`STEPS_MARKER`, indices the states ``s_1..s_L``, data the actions (``-1``
for an omitted final action).  :func:`steps_item` turns such a row back into
the item, with the MDP.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..core.feedback import FeedbackItem, reduced_row, segment_feature_counts
from ..core.mdp import MDP

__all__ = ["STEPS_MARKER", "decode_rows", "encode_item", "encode_row", "steps_item"]

_HEAD = 8
_PER_NNZ = 12
#: The ``value`` of a demonstration row that holds the steps (a feature-count row has value 0).
STEPS_MARKER = -1.0


def encode_row(indices: np.ndarray, data: np.ndarray, value: float) -> bytes:
    """The blob of one row."""
    return (
        np.asarray([value], dtype="<f8").tobytes()
        + np.asarray(data, dtype="<f8").tobytes()
        + np.asarray(indices, dtype="<i4").tobytes()
    )


def encode_item(item: FeedbackItem) -> bytes:
    """The blob of an item: its steps (a demonstration with steps) or its :func:`reduced_row`."""
    if item.kind == "demonstration" and item.steps is not None:
        steps = np.asarray(item.steps)
        return encode_row(steps[:, 1], steps[:, 2].astype(np.float64), STEPS_MARKER)
    return encode_row(*reduced_row(item))


def steps_item(
    mdp: MDP, states: np.ndarray, actions: np.ndarray, item_id: str | None, source: str | None
) -> FeedbackItem:
    """The demonstration a steps row encodes (:data:`STEPS_MARKER`).

    Raises
    ------
    FeedbackError
        States or actions that do not fit the MDP.
    """
    s = np.asarray(states, dtype=np.int64)
    a = np.asarray(actions, dtype=np.int64)
    known = a[a >= 0]
    counts = segment_feature_counts(mdp, s, known if known.size else None)
    steps = np.column_stack([np.arange(s.size), s, a]).astype(np.int32)
    return FeedbackItem("demonstration", (counts,), None, item_id, source, steps)


def decode_rows(
    blobs: Sequence[bytes | None],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Decode many blobs into CSR pieces (vectorised).

    Returns
    -------
    ok : (n,) bool ndarray
        Which blobs decoded (None or a malformed length is False).
    indptr, indices, data, values : ndarray
        The rows of the decoded blobs only, in order.
    """
    sizes = np.fromiter(
        (-1 if b is None else len(b) for b in blobs), dtype=np.int64, count=len(blobs)
    )
    ok = (sizes >= _HEAD) & ((sizes - _HEAD) % _PER_NNZ == 0)
    good = np.flatnonzero(ok)
    nnz = (sizes[good] - _HEAD) // _PER_NNZ
    indptr = np.zeros(good.size + 1, dtype=np.int64)
    np.cumsum(nnz, out=indptr[1:])
    total = int(indptr[-1])
    if good.size == 0:
        return ok, indptr, np.zeros(0, np.int32), np.zeros(0), np.zeros(0)
    pad = (-sizes[good]) % 8  # 4 bytes after a blob with an odd nnz
    zeros = b"\0" * 8
    joined = b"".join(blobs[i] + zeros[:p] for i, p in zip(good.tolist(), pad.tolist()))
    starts = np.zeros(good.size, dtype=np.int64)
    np.cumsum((sizes[good] + pad)[:-1], out=starts[1:])
    as_f8 = np.frombuffer(joined, dtype="<f8")
    as_i4 = np.frombuffer(joined, dtype="<i4")
    values = as_f8[starts // 8].astype(np.float64)
    # element k of row j: data at word starts_j/8 + 1 + k, index at int starts_j/4 + 2 + 2 nnz_j + k
    within = np.arange(total, dtype=np.int64) - np.repeat(indptr[:-1], nnz)
    data = as_f8[np.repeat(starts // 8 + 1, nnz) + within].astype(np.float64)
    indices = as_i4[np.repeat(starts // 4 + 2 + 2 * nnz, nnz) + within].astype(np.int32)
    return ok, indptr, indices, data, values
