"""One learner per store: an exclusive ``flock`` on a lock file beside the store.

A store has one writer (its in-memory counters and sequence numbers assume it),
so :class:`~.store.FeedbackStore` takes :class:`StoreLock` before it opens the
database.  The lock is the kernel's: ``flock(LOCK_EX | LOCK_NB)`` on
``<store>.lock``, held as long as the file stays open.  The kernel drops it
when the process ends however it ends (``kill -9``, a crash), so a lock is
never stale and there is nothing to clean up; a second open of the same store,
in another process or in the same one, fails at once instead of waiting.

The lock file holds ``{"pid": ..., "owner": ...}`` of the holder, for the error
message of the one that is refused.  It stays beside the store after the lock
is released: removing it would race with a process that has just opened it.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

__all__ = ["LOCK_SUFFIX", "LockHeld", "StoreLock", "lock_path"]

#: Appended to the store's file name to name its lock file.
LOCK_SUFFIX = ".lock"


class LockHeld(Exception):
    """Another open file (another learner) holds the lock; ``holder`` says who, as far as is known."""

    def __init__(self, path: Path, holder: str) -> None:
        super().__init__(f"{path} is held by {holder}")
        self.path = path
        self.holder = holder


def lock_path(store_path: Path) -> Path:
    """``<store>.lock``, beside the store."""
    return store_path.with_name(store_path.name + LOCK_SUFFIX)


def _holder(path: Path) -> str:
    """Who holds the lock, from the file's content: ``"/r1/feedback_irl (pid 1234)"``."""
    try:
        info = json.loads(path.read_text(encoding="utf-8") or "{}")
    except (OSError, ValueError):
        info = {}
    if not isinstance(info, dict):
        info = {}
    owner = str(info.get("owner") or "another process")
    return f"{owner} (pid {info['pid']})" if isinstance(info.get("pid"), int) else owner


class StoreLock:
    """The held lock of one store (see the module docstring); :meth:`release` gives it back.

    Use :meth:`acquire` to get one.
    """

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, store_path: Path, owner: str = "") -> StoreLock:
        """Take the lock of the store at ``store_path`` without waiting.

        Parameters
        ----------
        store_path : Path
            The store's database file (its directory must exist).
        owner : str
            Who takes it (a node's fully qualified name), for the message of a refused second opener.

        Raises
        ------
        LockHeld
            Another open file holds the lock.
        OSError
            The lock file cannot be opened, or its file system cannot lock (``ENOLCK``, ``EOPNOTSUPP``).
        """
        path = lock_path(store_path)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockHeld(path, _holder(path)) from None
        except OSError:
            os.close(fd)
            raise
        try:
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps({"pid": os.getpid(), "owner": owner}).encode())
        except OSError:
            pass  # the lock holds all the same; only the refusal message knows less
        return cls(path, fd)

    @property
    def held(self) -> bool:
        """Whether :meth:`release` has not been called yet."""
        return self._fd is not None

    def release(self) -> None:
        """Give the lock back (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)
