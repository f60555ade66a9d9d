"""A one-dimensional array that grows by appending, with amortised O(1) cost per entry.

The solver keeps one value per constraint row (scale, offset, reward-level
coupling, ...) for the whole lifetime of the feedback.  Rebuilding such arrays
on every call costs O(stored rows); :class:`GrowableArray` appends into spare
capacity instead and doubles it when full, so a call pays for the new rows only
(plus, amortised, at most one more copy of each entry).
"""

from __future__ import annotations

import numpy as np

__all__ = ["GrowableArray"]


class GrowableArray:
    """Append-only 1-D buffer; :attr:`view` is the used part (valid until the next append).

    Parameters
    ----------
    dtype : numpy dtype
    capacity : int
        Initial capacity.

    Attributes
    ----------
    moved : int
        Entries copied so far because the buffer grew (the amortised part of the cost).
    """

    def __init__(self, dtype: np.dtype | type, capacity: int = 64) -> None:
        self._data = np.empty(max(int(capacity), 1), dtype=dtype)
        self._n = 0
        self.moved = 0

    def __len__(self) -> int:
        return self._n

    @property
    def view(self) -> np.ndarray:
        """The used entries (a view into the buffer; do not keep it across appends)."""
        return self._data[: self._n]

    def reserve(self, n: int) -> None:
        """Make room for ``n`` more entries (at least doubling the capacity when it grows)."""
        need = self._n + int(n)
        if need > self._data.size:
            grown = np.empty(max(need, 2 * self._data.size), dtype=self._data.dtype)
            grown[: self._n] = self._data[: self._n]
            self.moved += self._n
            self._data = grown

    def extend(self, values: np.ndarray) -> None:
        """Append ``values`` (cast to the buffer's dtype)."""
        values = np.asarray(values)
        k = int(values.size)
        self.reserve(k)
        self._data[self._n : self._n + k] = values.ravel()
        self._n += k

    def clear(self) -> None:
        """Forget every entry (the capacity stays)."""
        self._n = 0

    def nbytes(self) -> int:
        """Bytes of the buffer, spare capacity included (untouched pages are not resident)."""
        return int(self._data.nbytes)
