"""Sparse feature counts, and the append-only sparse row buffers that hold many of them.

:class:`SparseCounts` is one segment's ``phi(segment)`` with only its non-zero
features.  :class:`GrowableRows` keeps many such rows in amortised-doubling
buffers and exposes them as zero-copy CSR views, so one append costs O(nnz of
the row), never a rebuild; :meth:`GrowableRows.select` compacts after a forget.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .feedback_error import FeedbackError

__all__ = ["GrowableRows", "SparseCounts"]


@dataclass(frozen=True)
class SparseCounts:
    """A sparse feature-count vector: sorted unique ``indices`` with their ``values``."""

    indices: np.ndarray  # int32, sorted, unique
    values: np.ndarray  # float64

    @classmethod
    def from_dense(cls, vector: Sequence[float] | np.ndarray) -> SparseCounts:
        """Keep the non-zero entries of a dense ``(K,)`` vector."""
        vec = np.asarray(vector, dtype=np.float64).ravel()
        idx = np.flatnonzero(vec)
        return cls(idx.astype(np.int32), vec[idx])

    @classmethod
    def from_pairs(cls, indices: Sequence[int], values: Sequence[float]) -> SparseCounts:
        """Sum duplicate indices and sort (``{"indices": [...], "values": [...]}`` form)."""
        idx = np.asarray(indices, dtype=np.int64).ravel()
        val = np.asarray(values, dtype=np.float64).ravel()
        if idx.shape != val.shape:
            raise FeedbackError("feature_counts", f"{idx.size} indices but {val.size} values")
        uniq, inv = np.unique(idx, return_inverse=True)
        summed = np.zeros(uniq.size)
        np.add.at(summed, inv, val)
        keep = summed != 0
        return cls(uniq[keep].astype(np.int32), summed[keep])

    def to_dense(self, n_features: int) -> np.ndarray:
        """Dense ``(K,)`` copy."""
        out = np.zeros(n_features)
        out[self.indices] = self.values
        return out

    def dot(self, theta: np.ndarray) -> float:
        """``theta . phi``."""
        return float(self.values @ theta[self.indices])


def _grown(array: np.ndarray, used: int, capacity: int) -> np.ndarray:
    """A new buffer of ``capacity`` holding the first ``used`` entries (``np.resize`` also fills the rest)."""
    out = np.empty(capacity, dtype=array.dtype)
    out[:used] = array[:used]
    return out


#: Rows removed at once up to which :meth:`GrowableRows.select` copies the runs between them.
_RUN_COPY_LIMIT = 100_000
#: Largest number of stored entries that int32 row pointers and column indices can address.
_INT32_MAX = int(np.iinfo(np.int32).max)


class GrowableRows:
    """Append-only sparse rows with amortised O(1) growth and zero-copy CSR views.

    Each row also carries a float ``value`` and a float ``norm`` (its Euclidean norm,
    1 for an all-zero row) used to scale constraints.

    Row pointers and column indices share one integer type (int32 until more
    than 2**31 - 1 entries are stored, then int64): scipy multiplies a CSR matrix
    with mixed index types 2.5x slower (1,000,000 rows of 37 entries: 0.09 s
    against 0.035 s per product).
    """

    def __init__(self, n_cols: int, capacity_rows: int = 64, capacity_nnz: int = 1024) -> None:
        self.n_cols = n_cols
        self.n_rows = 0
        self.nnz = 0
        self._indptr = np.zeros(capacity_rows + 1, dtype=np.int32)
        self._indices = np.empty(capacity_nnz, dtype=np.int32)
        self._data = np.empty(capacity_nnz, dtype=np.float64)
        self._values = np.empty(capacity_rows, dtype=np.float64)
        self._norms = np.empty(capacity_rows, dtype=np.float64)
        self._view: sp.csr_matrix | None = None
        self._shared = False  # True for a snapshot: copy the buffers before the first append

    def _reserve(self, rows: int, nnz: int) -> None:
        if self.nnz + nnz > _INT32_MAX and self._indptr.dtype != np.int64:
            self._indptr = self._indptr.astype(np.int64)
            self._indices = self._indices.astype(np.int64)
        if self.n_rows + rows + 1 > self._indptr.size:
            cap = max(2 * self._indptr.size, self.n_rows + rows + 1)
            self._indptr = _grown(self._indptr, self.n_rows + 1, cap)
            self._values = _grown(self._values, self.n_rows, cap)
            self._norms = _grown(self._norms, self.n_rows, cap)
        if self.nnz + nnz > self._indices.size:
            cap = max(2 * self._indices.size, self.nnz + nnz)
            self._indices = _grown(self._indices, self.nnz, cap)
            self._data = _grown(self._data, self.nnz, cap)

    def _unshare(self) -> None:
        """Copy-on-write: a snapshot shares its buffers with the set it came from until it grows."""
        if self._shared:
            self._indptr, self._indices, self._data = (
                self._indptr.copy(),
                self._indices.copy(),
                self._data.copy(),
            )
            self._values, self._norms = self._values.copy(), self._norms.copy()
            self._shared = False

    def reserve(self, rows: int, nnz: int) -> None:
        """Make room for ``rows`` more rows with ``nnz`` entries (no growth copies when the size is known)."""
        self._unshare()
        self._reserve(int(rows), int(nnz))
        self._view = None

    def append(self, indices: np.ndarray, data: np.ndarray, value: float = 0.0) -> int:
        """Append one row (``indices`` sorted, unique); returns its row number."""
        self._unshare()
        k = int(indices.size)
        self._reserve(1, k)
        self._indices[self.nnz : self.nnz + k] = indices
        self._data[self.nnz : self.nnz + k] = data
        self.nnz += k
        self._values[self.n_rows] = value
        norm = float(np.sqrt(data @ data)) if k else 0.0
        self._norms[self.n_rows] = norm if norm > 0 else 1.0
        self.n_rows += 1
        self._indptr[self.n_rows] = self.nnz
        self._view = None
        return self.n_rows - 1

    def append_rows(
        self, indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, values: np.ndarray
    ) -> None:
        """Append many rows at once (CSR pieces: ``indptr`` of length ``n + 1`` starting at 0)."""
        n = int(values.size)
        if n == 0:
            return
        self._unshare()
        k = int(indptr[-1])
        self._reserve(n, k)
        self._indices[self.nnz : self.nnz + k] = indices
        self._data[self.nnz : self.nnz + k] = data
        self._values[self.n_rows : self.n_rows + n] = values
        squares = np.zeros(n)
        lengths = np.diff(indptr)
        nonempty = lengths > 0
        if k:
            sums = np.add.reduceat(data * data, indptr[:-1][nonempty])
            squares[nonempty] = sums
        norms = np.sqrt(squares)
        self._norms[self.n_rows : self.n_rows + n] = np.where(norms > 0, norms, 1.0)
        self._indptr[self.n_rows + 1 : self.n_rows + n + 1] = self.nnz + indptr[1:]
        self.nnz += k
        self.n_rows += n
        self._view = None

    def select(self, keep: np.ndarray, *, in_place: bool = False) -> GrowableRows:
        """A new set of the rows where ``keep`` is True, in order, with this one's spare capacity.

        The kept entries are compressed straight into buffers as large as this set's, so the
        rows appended next do not copy them again (at 1,000,000 rows of 37 entries, a copy of
        450 MB); norms and values are taken over, not recomputed.

        With ``in_place`` the rows are compressed within this set's own buffers, which are
        then the result's: no new memory to fault in (at 1,000,000 rows that was most of the
        cost, docs/decisions/009).  This set, and every snapshot that shares its buffers, must
        not be used afterwards (a solver worker's replica, which nothing else reads).
        """
        keep = np.asarray(keep, dtype=bool)
        if in_place and not self._shared:
            return self._compress(keep)
        n, nnz = self.n_rows, self.nnz
        lengths = np.diff(self._indptr[: n + 1])
        out = GrowableRows.__new__(GrowableRows)
        out.n_cols, out._view, out._shared = self.n_cols, None, False
        out._indptr = np.zeros(self._indptr.size, dtype=self._indptr.dtype)
        out._indices = np.empty(self._indices.size, dtype=self._indices.dtype)
        out._data = np.empty(self._data.size, dtype=self._data.dtype)
        out._values = np.empty(self._values.size, dtype=self._values.dtype)
        out._norms = np.empty(self._norms.size, dtype=self._norms.dtype)
        kept_lengths = lengths[keep]
        out.n_rows, out.nnz = int(kept_lengths.size), int(kept_lengths.sum())
        gone = np.flatnonzero(~keep)
        if gone.size <= _RUN_COPY_LIMIT:
            # few rows go: copy the runs between them (memcpy speed; a boolean pass over every
            # entry into fresh buffers took 1.2 s at 37,000,000 entries, the runs 0.07 s)
            bounds = np.concatenate([[-1], gone, [n]])
            at = 0
            for a, b in zip((bounds[:-1] + 1).tolist(), bounds[1:].tolist()):
                lo, hi = int(self._indptr[a]), int(self._indptr[b])
                if hi > lo:
                    out._indices[at : at + hi - lo] = self._indices[lo:hi]
                    out._data[at : at + hi - lo] = self._data[lo:hi]
                    at += hi - lo
        else:
            entries = np.repeat(keep, lengths)
            out._indices[: out.nnz] = self._indices[:nnz][entries]
            out._data[: out.nnz] = self._data[:nnz][entries]
        np.cumsum(kept_lengths, out=out._indptr[1 : out.n_rows + 1])
        out._values[: out.n_rows] = self._values[:n][keep]
        out._norms[: out.n_rows] = self._norms[:n][keep]
        return out

    def _compress(self, keep: np.ndarray) -> GrowableRows:
        """:meth:`select` within this set's buffers: the runs between removed rows move down."""
        n = self.n_rows
        indptr = self._indptr
        lengths = np.diff(indptr[: n + 1])
        kept_lengths = lengths[keep]
        gone = np.flatnonzero(~keep)
        if gone.size <= _RUN_COPY_LIMIT:
            bounds = np.concatenate([[-1], gone, [n]])
            at = int(indptr[int(gone[0])]) if gone.size else int(indptr[n])
            for a, b in zip((bounds[1:-1] + 1).tolist(), bounds[2:].tolist()):
                lo, hi = int(indptr[a]), int(indptr[b])
                if hi > lo:  # moves down (at <= lo): numpy copies overlapping runs safely
                    self._indices[at : at + hi - lo] = self._indices[lo:hi]
                    self._data[at : at + hi - lo] = self._data[lo:hi]
                    at += hi - lo
        else:
            entries = np.repeat(keep, lengths)
            m = int(kept_lengths.sum())
            self._indices[:m] = self._indices[: self.nnz][entries]
            self._data[:m] = self._data[: self.nnz][entries]
        self.n_rows, self.nnz = int(kept_lengths.size), int(kept_lengths.sum())
        np.cumsum(kept_lengths, out=indptr[1 : self.n_rows + 1])
        self._values[: self.n_rows] = self._values[:n][keep]
        self._norms[: self.n_rows] = self._norms[:n][keep]
        self._view = None
        return self

    def matrix(self) -> sp.csr_matrix:
        """The rows as a CSR matrix sharing this object's buffers (do not mutate)."""
        if self._view is None:
            m = sp.csr_matrix((self.n_rows, self.n_cols))
            m.data = self._data[: self.nnz]
            m.indices = self._indices[: self.nnz]
            m.indptr = self._indptr[: self.n_rows + 1]
            self._view = m
        return self._view

    @property
    def values(self) -> np.ndarray:
        """Per-row value (stars, oracle reward, ...), shape ``(n_rows,)``."""
        return self._values[: self.n_rows]

    @property
    def norms(self) -> np.ndarray:
        """Per-row Euclidean norm (1 for empty rows), shape ``(n_rows,)``."""
        return self._norms[: self.n_rows]

    def row(self, i: int) -> SparseCounts:
        """Row ``i`` as :class:`SparseCounts` (a copy)."""
        a, b = self._indptr[i], self._indptr[i + 1]
        return SparseCounts(self._indices[a:b].copy(), self._data[a:b].copy())

    def snapshot(self) -> GrowableRows:
        """An O(1) frozen view of the rows present now.

        Safe against later appends to either side: the original writes only past
        the snapshot's end (growth reallocates, the snapshot keeps the old buffers),
        and the snapshot copies its buffers before its own first append.
        """
        snap = GrowableRows.__new__(GrowableRows)
        snap.n_cols, snap.n_rows, snap.nnz = self.n_cols, self.n_rows, self.nnz
        snap._indptr, snap._indices, snap._data = self._indptr, self._indices, self._data
        snap._values, snap._norms, snap._view = self._values, self._norms, None
        snap._shared = True
        return snap

    def nbytes(self) -> int:
        """Bytes held by the buffers (including spare capacity)."""
        return sum(
            a.nbytes for a in (self._indptr, self._indices, self._data, self._values, self._norms)
        )
