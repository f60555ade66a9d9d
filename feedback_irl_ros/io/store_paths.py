"""Where a learner keeps its store by default: one directory per fully qualified node name."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["STORE_FILE_NAME", "data_directory", "default_store_path", "legacy_default_store_path"]

#: The file name of a default store, in its node's directory.
STORE_FILE_NAME = "feedback.sqlite3"


def data_directory() -> Path:
    """``$XDG_DATA_HOME/feedback_irl_ros`` (default ``~/.local/share/feedback_irl_ros``).

    Per the XDG base-directory spec a relative or empty ``XDG_DATA_HOME`` is ignored.
    """
    base = os.environ.get("XDG_DATA_HOME", "")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".local" / "share"
    return root / "feedback_irl_ros"


def default_store_path(node: str) -> Path:
    """The default store of the node with fully qualified name ``node``: one directory per name.

    ``/feedback_irl`` -> ``<data>/feedback_irl/feedback.sqlite3``, ``/robot1/feedback_irl`` ->
    ``<data>/robot1/feedback_irl/feedback.sqlite3`` (``<data>`` is :func:`data_directory`).  ROS
    name tokens hold only letters, digits and underscores, so two names never share a directory
    and no name reaches outside ``<data>``; a name that is not such a fully qualified name is refused.

    Raises
    ------
    ValueError
        ``node`` is not an absolute ROS name (``/ns/name``).
    """
    tokens = node.split("/")
    if not node.startswith("/") or not all(
        t and (t[0].isalpha() or t[0] == "_") and t.replace("_", "").isalnum() and t.isascii()
        for t in tokens[1:]
    ):
        raise ValueError(f"not a fully qualified node name: {node!r}")
    return data_directory().joinpath(*tokens[1:], STORE_FILE_NAME)


def legacy_default_store_path() -> Path:
    """``<data>/feedback.sqlite3``: the default store of every learner before stores were per node."""
    return data_directory() / STORE_FILE_NAME
