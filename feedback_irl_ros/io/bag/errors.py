"""The exception and the warning category of the bag package."""

from __future__ import annotations


class BagError(RuntimeError):
    """A bag cannot be written or read; the message names the path."""


class BagWarning(UserWarning):
    """A recoverable bag problem (truncated file, missing metadata.yaml ...)."""
