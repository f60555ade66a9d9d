"""A solver checkpoint as one blob: ``np.savez`` arrays, JSON meta and a SHA-256 to check both."""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["decode_checkpoint", "encode_checkpoint"]

_SAVEZ_PARAMETERS = ("file", "allow_pickle")  # names np.savez would not store as arrays


def encode_checkpoint(
    arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]
) -> tuple[bytes, str, str]:
    """``(blob, meta_text, sha256)`` of a solver state.

    Raises
    ------
    TypeError
        An object array (checkpoints are loaded with ``allow_pickle=False``).
    ValueError
        An array named like a parameter of ``np.savez``.
    """
    buf = io.BytesIO()
    clean: dict[str, np.ndarray] = {}
    for name, arr in arrays.items():
        a = np.asarray(arr)
        if a.dtype.hasobject:
            raise TypeError(
                f"checkpoint array {name!r} has object dtype; only numeric arrays are stored"
            )
        if str(name) in _SAVEZ_PARAMETERS:
            raise ValueError(f"checkpoint array name {name!r} is a parameter of np.savez")
        clean[str(name)] = a
    # np.savez(file, *args, allow_pickle, **kwds): no name is one of its parameters (checked above)
    np.savez(buf, **clean)  # type: ignore[arg-type]
    blob = buf.getvalue()
    return blob, json.dumps(dict(meta), sort_keys=True), hashlib.sha256(blob).hexdigest()


def decode_checkpoint(
    blob: object, meta_text: str, digest: str
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and meta of a blob written by :func:`encode_checkpoint`.

    Raises
    ------
    ValueError
        The hash does not match, or the meta is not a JSON object.
    Exception
        Whatever ``np.load`` or ``json.loads`` raise on a damaged blob.
    """
    if not isinstance(blob, bytes) or hashlib.sha256(blob).hexdigest() != digest:
        raise ValueError("SHA-256 of the blob does not match")
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    meta = json.loads(meta_text)
    if not isinstance(meta, dict):
        raise ValueError("meta is not a JSON object")
    return arrays, meta
