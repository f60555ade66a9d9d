"""The feedback store's exceptions and warning, apart so that every store module can raise them."""

__all__ = [
    "StoreCorruptError",
    "StoreError",
    "StoreLockedError",
    "StoreMismatchError",
    "StoreWarning",
]


class StoreError(RuntimeError):
    """Any failure of the feedback store; the message names the store path."""


class StoreMismatchError(StoreError):
    """The store was written for another MDP (different S, A, K, T or content digest)."""


class StoreCorruptError(StoreError):
    """The file is not a (complete, consistent) feedback store."""


class StoreLockedError(StoreError):
    """Another open store (another learner) holds this store's lock; the message says who."""


class StoreWarning(UserWarning):
    """A recoverable store problem, e.g. a corrupt checkpoint that is ignored."""
