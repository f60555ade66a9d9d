"""Binary form of an accepted item's constraint row, stored beside its JSON payload.

A restart rebuilds the feedback set from the store.  Parsing a million JSON
payloads again (and re-counting their segments) takes minutes; the row each
item contributes (:func:`feedback_irl_ros.core.feedback.reduced_row`) is a few
numbers, so the store keeps it as a blob and the reload only decodes it.

Layout, little-endian: ``float64 value`` then ``nnz`` x ``int32`` indices then
``nnz`` x ``float64`` data (``nnz`` follows from the length: 8 + 12 nnz bytes).
A blob that does not fit this layout is reported as undecodable, and the caller
falls back to the payload.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ..core.feedback import FeedbackItem, reduced_row

__all__ = ["encode_row", "encode_item", "decode_rows"]

_HEAD = 8
_PER_NNZ = 12


def encode_row(indices: np.ndarray, data: np.ndarray, value: float) -> bytes:
    """The blob of one row."""
    return (np.asarray([value], dtype="<f8").tobytes() + np.asarray(indices, dtype="<i4").tobytes()
            + np.asarray(data, dtype="<f8").tobytes())


def encode_item(item: FeedbackItem) -> bytes:
    """The blob of an item's :func:`reduced_row`."""
    return encode_row(*reduced_row(item))


def decode_rows(blobs: Sequence[Optional[bytes]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                           np.ndarray]:
    """Decode many blobs into CSR pieces.

    Returns
    -------
    ok : (n,) bool ndarray
        Which blobs decoded (None or a malformed length is False).
    indptr, indices, data, values : ndarray
        The rows of the decoded blobs only, in order.
    """
    ok = np.zeros(len(blobs), dtype=bool)
    lengths = []
    good = []
    for i, blob in enumerate(blobs):
        if blob is None:
            continue
        size = len(blob)
        if size < _HEAD or (size - _HEAD) % _PER_NNZ:
            continue
        ok[i] = True
        lengths.append((size - _HEAD) // _PER_NNZ)
        good.append(blob)
    n = len(good)
    indptr = np.zeros(n + 1, dtype=np.int64)
    if n:
        np.cumsum(lengths, out=indptr[1:])
    total = int(indptr[-1])
    indices = np.empty(total, dtype=np.int32)
    data = np.empty(total, dtype=np.float64)
    values = np.empty(n, dtype=np.float64)
    for j, blob in enumerate(good):
        nnz = lengths[j]
        a = int(indptr[j])
        values[j] = np.frombuffer(blob, dtype="<f8", count=1)[0]
        indices[a:a + nnz] = np.frombuffer(blob, dtype="<i4", count=nnz, offset=_HEAD)
        data[a:a + nnz] = np.frombuffer(blob, dtype="<f8", count=nnz, offset=_HEAD + 4 * nnz)
    return ok, indptr, indices, data, values
