"""Durable, append-only feedback store in SQLite (WAL mode).

A robot learns for months.  Every accepted feedback item is committed here
*before* it counts for learning, so a crash, ``kill -9`` or power cut never
loses an acknowledged item: after a restart the learner replays the store
(optionally starting from the latest solver checkpoint) and continues.

Layout
------
``meta``
    Key/value text: schema version and the :class:`MDPSignature` the store
    was created for.  Opening a store with another MDP is refused, because
    stored feature indices / states would silently mean something else.
``items``
    One row per accepted item: ``seq`` (the rowid: 1, 2, ...; rows are never
    deleted, so a seq is never reused and has no gaps), ``kind``,
    ``item_id`` (unique when not NULL; many NULLs allowed), ``received_ns``
    and ``payload`` (the raw JSON message text exactly as accepted).
``forgets``
    One row per applied forget request (:meth:`FeedbackStore.forget`): when, who
    asked, why, the selection as JSON, how many items of each kind it tombstoned,
    its ``request_id`` (a repeated request is applied once) and whether the
    items were purged.  ``items.forgotten`` names the forget that tombstoned an
    item (NULL while it counts); a tombstoned item keeps its ``item_id``, so a
    replay of it stays a duplicate.
``checkpoint``
    At most one row: the latest solver state as one ``np.savez`` blob plus
    JSON meta, its SHA-256 and ``upto_seq`` (the last item folded into it).

Durability
----------
The database runs in WAL mode with one connection.  Every :meth:`append` is
its own transaction and is committed when the call returns:

* against a *process* crash (``kill -9``, segfault, OOM kill) a committed
  transaction is safe with any ``synchronous`` setting, because the WAL
  frames are already in the operating system's page cache;
* against *power loss / kernel panic*, ``synchronous="FULL"`` (the default)
  fsyncs the WAL on every commit, so a committed item is on stable storage
  when :meth:`append` returns.  ``synchronous="NORMAL"`` only fsyncs at WAL
  checkpoints: the database stays consistent, but the most recent commits
  (up to the last checkpoint, i.e. up to ~1000 pages of recent appends) may
  be rolled back after a power cut.  NORMAL is therefore only acceptable
  when the feedback source can re-send (idempotent ``item_id``).

One learner uses a store at a time: the in-memory per-kind counters and
sequence numbers assume a single writer.  :class:`FeedbackStore` holds an
exclusive lock on ``<store>.lock`` while it is open (:mod:`.store_lock`; the
kernel releases it when the process dies, ``kill -9`` included) and refuses a
store that another open :class:`FeedbackStore` holds, in this process or in
another, with :class:`StoreLockedError`.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import sqlite3
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .store_lock import LockHeld, StoreLock

__all__ = [
    "SCHEMA_VERSION",
    "STORE_FILE_NAME",
    "FeedbackStore",
    "ForgetOutcome",
    "ForgetRecord",
    "MDPSignature",
    "Selection",
    "StoreCorruptError",
    "StoreError",
    "StoreLockedError",
    "StoreMismatchError",
    "StoreWarning",
    "StoredItem",
    "data_directory",
    "default_store_path",
    "legacy_default_store_path",
    "stored_signature",
]

#: Version of the on-disk layout written by this module (2 added ``items.reduced``, 3 ``items.source``,
#: 4 ``items.forgotten`` and the ``forgets`` table; older stores are migrated on open: version-1 items
#: keep ``reduced = NULL``, the ``source`` of version-2 items is read from their payloads once).
SCHEMA_VERSION = 4

_SQLITE_MAGIC = b"SQLite format 3\x00"
_SYNCHRONOUS_MODES = ("OFF", "NORMAL", "FULL", "EXTRA")
_SIGNATURE_FIELDS = ("n_states", "n_actions", "n_features", "horizon", "digest")
_REQUIRED_TABLES = ("meta", "items", "checkpoint")
#: Ids bound per SQL statement when selecting items by id (SQLite's default limit is 32,766).
_ID_CHUNK = 500
_SAVEZ_PARAMETERS = ("file", "allow_pickle")  # names np.savez would not store as arrays

_SCHEMA_SQL = """
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE items (
    seq         INTEGER PRIMARY KEY,
    kind        TEXT    NOT NULL,
    item_id     TEXT,
    received_ns INTEGER NOT NULL,
    payload     TEXT    NOT NULL,
    reduced     BLOB,
    source      TEXT,
    forgotten   INTEGER
);
CREATE UNIQUE INDEX items_item_id ON items(item_id);
CREATE INDEX items_received ON items(received_ns);
CREATE TABLE forgets (
    id           INTEGER PRIMARY KEY,
    request_id   TEXT UNIQUE,
    applied_ns   INTEGER NOT NULL,
    requested_by TEXT,
    reason       TEXT,
    selection    TEXT NOT NULL,
    counts       TEXT NOT NULL,
    purged_ns    INTEGER
);
CREATE TABLE checkpoint (
    id       INTEGER PRIMARY KEY CHECK (id = 1),
    upto_seq INTEGER NOT NULL,
    saved_ns INTEGER NOT NULL,
    meta     TEXT    NOT NULL,
    blob     BLOB    NOT NULL,
    sha256   TEXT    NOT NULL
);
"""


@contextmanager
def _transaction(conn: sqlite3.Connection) -> Iterator[None]:
    """``BEGIN IMMEDIATE`` ... ``COMMIT``, or ``ROLLBACK`` and re-raise on any exception."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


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


@dataclass(frozen=True)
class MDPSignature:
    """What a store is bound to: the MDP dimensions and its content hash.

    Attributes
    ----------
    n_states, n_actions, n_features, horizon : int
        ``S``, ``A``, ``K`` and ``T`` of the MDP.
    digest : str
        ``MDP.signature()``, a hash of dynamics, features and initial distribution.
    """

    n_states: int
    n_actions: int
    n_features: int
    horizon: int
    digest: str

    @classmethod
    def from_mdp(cls, mdp: Any) -> MDPSignature:
        """Build the signature of a :class:`feedback_irl_ros.core.mdp.MDP`."""
        return cls(
            int(mdp.n_states),
            int(mdp.n_actions),
            int(mdp.n_features),
            int(mdp.horizon),
            str(mdp.signature()),
        )

    def as_meta(self) -> dict[str, str]:
        """The ``meta`` table rows describing this signature."""
        return {name: str(getattr(self, name)) for name in _SIGNATURE_FIELDS}


@dataclass(frozen=True, slots=True)
class StoredItem:
    """One stored feedback item, as read back.

    Attributes
    ----------
    seq : int
        Position in the store (1, 2, ...); strictly increasing, never reused.
    kind : str
        Feedback kind (``"preference"``, ...).
    item_id : str or None
        The sender's id, unique in the store when given.
    received_ns : int
        Wall-clock receive time in ns since the epoch.
    payload : str
        The raw JSON message text as accepted.
    reduced : bytes or None
        The item's constraint row (:mod:`.reduced`), when the writer stored it.
    """

    seq: int
    kind: str
    item_id: str | None
    received_ns: int
    payload: str
    reduced: bytes | None = None


@dataclass(frozen=True)
class Selection:
    """Which stored items a forget request means: every given criterion must hold (AND).

    Attributes
    ----------
    ids : tuple of str or None
        Item ids (``None``: any id).  An id that is not stored selects nothing.
    source : str or None
        The items' ``source`` (``None``: any source).
    since, until : float or None
        Received-time range in seconds since the epoch, ``since <= received < until``
        (``None``: unbounded on that side).
    """

    ids: tuple[str, ...] | None = None
    source: str | None = None
    since: float | None = None
    until: float | None = None

    def __post_init__(self) -> None:
        if self.ids is None and self.source is None and self.since is None and self.until is None:
            raise ValueError(
                "selection: give ids, source, since or until (an empty one would forget all)"
            )
        for name in ("since", "until"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and np.isfinite(value)):
                raise ValueError(f"{name}: must be a finite number of seconds, got {value!r}")
        if self.since is not None and self.until is not None and self.until < self.since:
            raise ValueError(f"until: {self.until} is before since {self.since}")

    def as_json(self) -> dict[str, Any]:
        """The given criteria as a JSON object (what the ``forgets`` table records)."""
        out: dict[str, Any] = {}
        if self.ids is not None:
            out["ids"] = list(self.ids)
        for name in ("source", "since", "until"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    def mask(
        self,
        ids: Sequence[str | None],
        sources: Sequence[str | None],
        received_ns: np.ndarray | None = None,
    ) -> np.ndarray:
        """Which of the items described by these lists it selects (for sets held outside a store).

        Raises
        ------
        ValueError
            A time range, and no receive times.
        """
        out = np.ones(len(ids), dtype=bool)
        if self.ids is not None:
            wanted = set(self.ids)
            out &= np.fromiter((x in wanted for x in ids), bool, len(ids))
        if self.source is not None:
            out &= np.fromiter((x == self.source for x in sources), bool, len(sources))
        if self.since is not None or self.until is not None:
            if received_ns is None:
                raise ValueError("since, until: the receive times of these items are not known")
            t = np.asarray(received_ns, dtype=np.int64)
            if self.since is not None:
                out &= t >= int(np.ceil(self.since * 1e9))
            if self.until is not None:
                out &= t < int(np.ceil(self.until * 1e9))
        return out

    def _where(self) -> tuple[str, list[Any]]:
        """SQL conditions on ``items`` besides the ids, and their parameters."""
        terms: list[str] = ["forgotten IS NULL"]
        params: list[Any] = []
        if self.source is not None:
            terms.append("source = ?")
            params.append(self.source)
        if self.since is not None:
            terms.append("received_ns >= ?")
            params.append(int(np.ceil(self.since * 1e9)))
        if self.until is not None:
            terms.append("received_ns < ?")
            params.append(int(np.ceil(self.until * 1e9)))
        return " AND ".join(terms), params


@dataclass(frozen=True)
class ForgetOutcome:
    """What one :meth:`FeedbackStore.forget` did.

    Attributes
    ----------
    forget_id : int
        The ``forgets`` row (the earlier one when ``repeated``).
    counts : dict of str to int
        Items tombstoned per kind.
    seqs : ndarray of int64
        Their store positions, ascending (empty when ``repeated``).
    repeated : bool
        The ``request_id`` had been applied before: nothing changed now.
    applied_ns : int
        When the forget was applied (ns since the epoch).
    """

    forget_id: int
    counts: dict[str, int]
    seqs: np.ndarray
    repeated: bool = False
    applied_ns: int = 0

    @property
    def total(self) -> int:
        """Items tombstoned."""
        return sum(self.counts.values())


@dataclass(frozen=True)
class ForgetRecord:
    """One row of the ``forgets`` table: who forgot what, when and why."""

    forget_id: int
    request_id: str | None
    applied_ns: int
    requested_by: str | None
    reason: str | None
    selection: dict[str, Any]
    counts: dict[str, int]
    purged_ns: int | None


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


def stored_signature(path: str | Path) -> MDPSignature:
    """The :class:`MDPSignature` a store was created for, read from its ``meta`` table.

    For tools that open a store without the MDP at hand (``forget``, ``export``).

    Raises
    ------
    StoreCorruptError
        Not a feedback store.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise StoreError(f"{path}: no such store")
    _check_sqlite_header(path)
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as conn:
            meta = dict(conn.execute("SELECT key, value FROM meta"))
        return MDPSignature(
            int(meta["n_states"]),
            int(meta["n_actions"]),
            int(meta["n_features"]),
            int(meta["horizon"]),
            str(meta["digest"]),
        )
    except (sqlite3.Error, KeyError, ValueError) as exc:
        raise StoreCorruptError(f"{path}: not a feedback store ({exc})") from None


def _check_sqlite_header(path: Path) -> None:
    """Cheap structural checks on the main database file before SQLite touches it.

    Catches files that are not SQLite at all (random bytes, overwritten header)
    and, when there is no pending WAL, files truncated below the size their
    header declares.
    """
    size = path.stat().st_size
    if size == 0:
        return  # a brand-new (or crashed-at-creation, hence empty) database
    with open(path, "rb") as fh:
        header = fh.read(100)
    if len(header) < 100 or not header.startswith(_SQLITE_MAGIC):
        raise StoreCorruptError(
            f"{path}: not an SQLite database (bad or missing file header); "
            "refusing to open it as a feedback store"
        )
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    if page_size < 512 or page_size & (page_size - 1):
        raise StoreCorruptError(f"{path}: corrupt SQLite header (page size {page_size})")
    change_counter = int.from_bytes(header[24:28], "big")
    n_pages = int.from_bytes(header[28:32], "big")
    valid_for = int.from_bytes(header[92:96], "big")
    wal = Path(f"{path}-wal")
    if wal.exists() and wal.stat().st_size > 0:
        # A crash during a WAL checkpoint can leave page 1 (with the new size) written before the
        # file is extended; SQLite completes the checkpoint from the WAL, so only quick_check decides.
        return
    if n_pages and change_counter == valid_for and size < n_pages * page_size:
        raise StoreCorruptError(
            f"{path}: database file is truncated ({size} bytes, header declares "
            f"{n_pages} pages of {page_size} bytes = {n_pages * page_size} bytes)"
        )


class FeedbackStore:
    """Append-only durable store of accepted feedback items.

    Parameters
    ----------
    path : str or Path
        SQLite file; created (with its parent directory) if missing.
    signature : MDPSignature
        The MDP this store belongs to.  A new store records it; an existing
        store must match it exactly.
    synchronous : {"FULL", "NORMAL", "EXTRA", "OFF"}
        SQLite ``PRAGMA synchronous``.  ``FULL`` (default) is durable against
        power loss; see the module docstring for what ``NORMAL`` risks.
    verify : bool
        Run ``PRAGMA quick_check`` on open (default).  It reads the whole file,
        which costs about a second per few hundred MB.
    owner : str
        Who opens it (a node's fully qualified name), named to whoever is refused the store
        while this one holds it.

    Raises
    ------
    StoreLockedError
        Another open store holds it (another learner; see the module docstring).
    StoreMismatchError
        The store was created for another MDP; the message names each
        differing field with the stored and the given value.
    StoreCorruptError
        Not a database, truncated, failing ``quick_check`` or missing tables.
    StoreError
        Other failures (unsupported schema version, WAL unavailable, I/O).

    Notes
    -----
    All methods are thread-safe: one ``sqlite3`` connection
    (``check_same_thread=False``) is shared and guarded by a lock, so ROS
    subscription callbacks on different executor threads may append at once.
    """

    def __init__(
        self,
        path: str | Path,
        signature: MDPSignature,
        *,
        synchronous: str = "FULL",
        verify: bool = True,
        owner: str = "",
    ) -> None:
        self.path = Path(path).expanduser()
        self.signature = signature
        sync = str(synchronous).upper()
        if sync not in _SYNCHRONOUS_MODES:
            raise ValueError(
                f"synchronous must be one of {_SYNCHRONOUS_MODES}, got {synchronous!r}"
            )
        self.synchronous = sync
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = None
        self._file_lock: StoreLock | None = None
        self._counts: dict[str, int] = {}
        self._max_seq = 0
        #: The schema version this store had before it was migrated on open (None: it was current).
        self.upgraded_from: int | None = None

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{self.path}: cannot create the store directory: {exc}") from exc
        if self.path.exists() and not self.path.is_file():
            raise StoreError(f"{self.path}: exists and is not a regular file")
        self._take_lock(owner)
        try:
            if self.path.exists():
                _check_sqlite_header(self.path)
            self._conn = sqlite3.connect(
                str(self.path), check_same_thread=False, isolation_level=None, timeout=10.0
            )
            self._open(verify)
        except StoreError:
            self._close_quietly()
            raise
        except sqlite3.DatabaseError as exc:
            self._close_quietly()
            raise StoreCorruptError(f"{self.path}: not a usable feedback store ({exc})") from exc
        except (sqlite3.Error, OSError) as exc:
            self._close_quietly()
            raise StoreError(f"{self.path}: cannot open the feedback store: {exc}") from exc
        except BaseException:
            self._close_quietly()
            raise

    # ------------------------------------------------------------------ opening
    def _take_lock(self, owner: str) -> None:
        """Hold the store's lock, or raise :class:`StoreLockedError`; warn where locks do not work."""
        try:
            self._file_lock = StoreLock.acquire(self.path, owner)
        except LockHeld as exc:
            raise StoreLockedError(
                f"{self.path}: in use by {exc.holder}; a store serves one learner at a time"
            ) from None
        except OSError as exc:
            warnings.warn(
                f"{self.path}: cannot lock the store ({exc}): nothing keeps a second learner "
                "from using it at the same time",
                StoreWarning,
                stacklevel=3,
            )

    def _open(self, verify: bool) -> None:
        conn = self._conn
        assert conn is not None
        conn.execute("PRAGMA busy_timeout = 10000")
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StoreError(
                f"{self.path}: cannot enable WAL journal mode (got {mode!r}); "
                "is the file system read-only or without shared-memory support?"
            )
        conn.execute(f"PRAGMA synchronous = {self.synchronous}")
        if verify:
            rows = [r[0] for r in conn.execute("PRAGMA quick_check(5)")]
            if rows != ["ok"]:
                raise StoreCorruptError(
                    f"{self.path}: database failed PRAGMA quick_check: {'; '.join(rows)}"
                )
        tables = {
            r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
        }
        user_tables = {t for t in tables if not t.startswith("sqlite_")}
        if not user_tables:
            self._create()
        else:
            missing = [t for t in _REQUIRED_TABLES if t not in tables]
            if missing:
                raise StoreCorruptError(
                    f"{self.path}: not a feedback store: missing table(s) {', '.join(missing)} "
                    f"(found {', '.join(sorted(user_tables))})"
                )
            self._check_meta()
        self._counts = {
            k: int(n)
            for k, n in conn.execute(
                "SELECT kind, COUNT(*) FROM items WHERE forgotten IS NULL GROUP BY kind"
            )
        }
        self._max_seq = int(conn.execute("SELECT COALESCE(MAX(seq), 0) FROM items").fetchone()[0])

    def _create(self) -> None:
        conn = self._conn
        assert conn is not None
        with _transaction(conn):
            for stmt in _SCHEMA_SQL.strip().split(";"):
                if stmt.strip():
                    conn.execute(stmt)
            meta = {
                "schema_version": str(SCHEMA_VERSION),
                "created_ns": str(time.time_ns()),
                **self.signature.as_meta(),
            }
            conn.executemany("INSERT INTO meta(key, value) VALUES (?, ?)", meta.items())

    def _check_meta(self) -> None:
        conn = self._conn
        assert conn is not None
        meta = dict(conn.execute("SELECT key, value FROM meta"))
        missing = [k for k in ("schema_version", *_SIGNATURE_FIELDS) if k not in meta]
        if missing:
            raise StoreCorruptError(
                f"{self.path}: feedback store meta table lacks {', '.join(missing)}"
            )
        try:
            version = int(meta["schema_version"])
        except ValueError:
            raise StoreCorruptError(
                f"{self.path}: bad schema_version {meta['schema_version']!r}"
            ) from None
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: store schema version {version} is newer than this software "
                f"supports ({SCHEMA_VERSION}); upgrade feedback_irl_ros"
            )
        if version < SCHEMA_VERSION:
            self.upgraded_from = version
        if version < 2:
            self._migrate_to_2()
        if version < 3:
            self._migrate_to_3()
        if version < 4:
            self._migrate_to_4()
        expected = self.signature.as_meta()
        diffs = [
            f"{name}: stored {meta[name]}, current {expected[name]}"
            for name in _SIGNATURE_FIELDS
            if meta[name] != expected[name]
        ]
        if diffs:
            raise StoreMismatchError(
                f"{self.path}: feedback store was written for a different MDP ({'; '.join(diffs)}). "
                "Use another store path for this MDP, or move the old store away to start over."
            )

    def _migrate_to_2(self) -> None:
        """Add ``items.reduced`` (NULL for the items already stored) in one transaction."""
        conn = self._conn
        assert conn is not None
        columns = {r[1] for r in conn.execute("PRAGMA table_info(items)")}
        with _transaction(conn):
            if "reduced" not in columns:
                conn.execute("ALTER TABLE items ADD COLUMN reduced BLOB")
            conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")

    def _migrate_to_3(self) -> None:
        """Add ``items.source``, filled from the stored payloads, in one transaction.

        The probabilistic model learns each source's noise, and a restart reads the
        source beside the constraint row instead of parsing every payload again.
        """
        conn = self._conn
        assert conn is not None
        columns = {r[1] for r in conn.execute("PRAGMA table_info(items)")}
        with _transaction(conn):
            if "source" not in columns:
                conn.execute("ALTER TABLE items ADD COLUMN source TEXT")
            try:  # SQLite's JSON functions are built in since 3.38 (and in most builds before)
                conn.execute(
                    "UPDATE items SET source = json_extract(payload, '$.source') "
                    "WHERE source IS NULL AND json_valid(payload) "
                    "AND json_type(payload, '$.source') = 'text'"
                )
            except sqlite3.OperationalError:
                pass  # no JSON functions: the old items keep no source
            conn.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")

    def _migrate_to_4(self) -> None:
        """Add ``items.forgotten`` (NULL: every stored item counts), the ``forgets`` table and an index
        of the receive times."""
        conn = self._conn
        assert conn is not None
        columns = {r[1] for r in conn.execute("PRAGMA table_info(items)")}
        with _transaction(conn):
            if "forgotten" not in columns:
                conn.execute("ALTER TABLE items ADD COLUMN forgotten INTEGER")
            forgets = _SCHEMA_SQL[_SCHEMA_SQL.index("CREATE TABLE forgets") :].split(";")[0]
            conn.execute(forgets.replace("CREATE TABLE", "CREATE TABLE IF NOT EXISTS"))
            # a received-time range selects by it (a full scan took 0.56 s at 1,000,000 items)
            conn.execute("CREATE INDEX IF NOT EXISTS items_received ON items(received_ns)")
            conn.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")

    def _close_quietly(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except sqlite3.Error:
                pass
            self._conn = None
        self._release_lock()

    def _release_lock(self) -> None:
        lock, self._file_lock = self._file_lock, None
        if lock is not None:
            lock.release()

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"{self.path}: feedback store is closed")
        return self._conn

    # ------------------------------------------------------------------ writing
    @staticmethod
    def _row(
        kind: str,
        payload: str,
        item_id: str | None = None,
        received_ns: int | None = None,
        reduced: bytes | None = None,
        source: str | None = None,
    ) -> tuple:
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"kind must be a non-empty string, got {kind!r}")
        if not isinstance(payload, str):
            raise TypeError(f"payload must be the JSON text (str), got {type(payload).__name__}")
        if item_id is not None and (not isinstance(item_id, str) or not item_id):
            raise ValueError(f"item_id must be a non-empty string or None, got {item_id!r}")
        if received_ns is None:
            received_ns = time.time_ns()
        elif isinstance(received_ns, bool) or not isinstance(received_ns, (int, np.integer)):
            raise TypeError(
                f"received_ns must be an int (ns since the epoch), got {received_ns!r}"
            )
        if reduced is not None and not isinstance(reduced, (bytes, bytearray, memoryview)):
            raise TypeError(f"reduced must be bytes or None, got {type(reduced).__name__}")
        if source is not None and not isinstance(source, str):
            raise TypeError(f"source must be a string or None, got {type(source).__name__}")
        return (
            kind,
            item_id,
            int(received_ns),
            payload,
            None if reduced is None else bytes(reduced),
            source,
        )

    def _insert(self, conn: sqlite3.Connection, row: tuple) -> int | None:
        cur = conn.execute(
            "INSERT INTO items(kind, item_id, received_ns, payload, reduced, source) "
            "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT(item_id) DO NOTHING",
            row,
        )
        if cur.rowcount == 0 or cur.lastrowid is None:
            return None
        return cur.lastrowid

    def append(
        self,
        kind: str,
        payload: str,
        item_id: str | None = None,
        received_ns: int | None = None,
        reduced: bytes | None = None,
        source: str | None = None,
    ) -> int | None:
        """Store one accepted item; committed (and, with FULL, fsynced) on return.

        Parameters
        ----------
        kind : str
            Feedback kind.
        payload : str
            Raw JSON text of the message as accepted.
        item_id : str, optional
            Sender's id.  Storing an id that is already present is a no-op.
        received_ns : int, optional
            Receive time in ns since the epoch (default: now).
        reduced : bytes, optional
            The item's constraint row (:mod:`.reduced`), for fast reloads.
        source : str, optional
            The message's ``source`` (kept beside the row for the same reason).

        Returns
        -------
        int or None
            The new ``seq``, or ``None`` if ``item_id`` was already stored
            (the first stored payload wins).
        """
        row = self._row(kind, payload, item_id, received_ns, reduced, source)
        with self._lock:
            conn = self._connection()
            try:
                seq = self._insert(conn, row)  # autocommit: one durable transaction
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: append failed: {exc}") from exc
            if seq is not None:
                self._counts[row[0]] = self._counts.get(row[0], 0) + 1
                self._max_seq = seq
            return seq

    def append_many(self, rows: Iterable[Sequence[Any]]) -> list[int | None]:
        """Store a burst of items in one transaction (all or nothing).

        Parameters
        ----------
        rows : iterable of tuple
            ``(kind, payload, item_id, received_ns, reduced, source)``; trailing
            ``item_id`` / ``received_ns`` / ``reduced`` / ``source`` may be omitted.

        Returns
        -------
        list of int or None
            One entry per row, as :meth:`append` would return.  A duplicate id
            inside the same burst is also reported as ``None``.
        """
        prepared = [self._row(*r) for r in rows]
        if not prepared:
            return []
        out: list[int | None] = []
        with self._lock:
            conn = self._connection()
            added: dict[str, int] = {}
            try:
                with _transaction(conn):
                    for row in prepared:
                        seq = self._insert(conn, row)
                        out.append(seq)
                        if seq is not None:
                            added[row[0]] = added.get(row[0], 0) + 1
            except sqlite3.Error as exc:
                raise StoreError(
                    f"{self.path}: append_many failed (nothing stored): {exc}"
                ) from exc
            for kind, n in added.items():
                self._counts[kind] = self._counts.get(kind, 0) + n
            stored = [s for s in out if s is not None]
            if stored:
                self._max_seq = max(self._max_seq, max(stored))
        return out

    # ------------------------------------------------------------------ forgetting
    def forget(
        self,
        selection: Selection,
        *,
        reason: str | None = None,
        requested_by: str | None = None,
        request_id: str | None = None,
        applied_ns: int | None = None,
        purge: bool = False,
    ) -> ForgetOutcome:
        """Tombstone the items that ``selection`` names and record who forgot them, when and why.

        One transaction: after a crash (``kill -9`` included) either every selected item
        is tombstoned and the request recorded, or nothing changed.  A ``request_id``
        that was applied before changes nothing (``repeated``), so a request re-sent
        after a crash, or replayed from a bag, is applied exactly once.  Items already
        tombstoned are not selected again.  A checkpoint whose state covers a
        tombstoned item is dropped in the same transaction: its multipliers and
        weights include what was forgotten.

        Parameters
        ----------
        selection : Selection
        reason, requested_by : str, optional
            Kept in the ``forgets`` table.
        request_id : str, optional
            The request's own id (idempotence).
        applied_ns : int, optional
            When (default: now).
        purge : bool
            Also :meth:`purge` the tombstoned items' contents (for privacy).

        Returns
        -------
        ForgetOutcome
        """
        applied = time.time_ns() if applied_ns is None else int(applied_ns)
        where, params = selection._where()
        with self._lock:
            conn = self._connection()
            try:
                with _transaction(conn):
                    if request_id is not None:
                        row = conn.execute(
                            "SELECT id, counts, applied_ns FROM forgets WHERE request_id = ?",
                            (request_id,),
                        ).fetchone()
                        if row is not None:
                            return ForgetOutcome(
                                int(row[0]),
                                json.loads(row[1]),
                                np.zeros(0, np.int64),
                                True,
                                int(row[2]),
                            )
                    cur = conn.execute(
                        "INSERT INTO forgets(request_id, applied_ns, requested_by, reason, "
                        "selection, counts) VALUES (?, ?, ?, ?, ?, '{}')",
                        (
                            request_id,
                            applied,
                            requested_by,
                            reason,
                            json.dumps(selection.as_json(), sort_keys=True),
                        ),
                    )
                    forget_id = int(cur.lastrowid or 0)
                    picked: list[tuple[int, str]] = []
                    statement = f"UPDATE items SET forgotten = ? WHERE {where}"
                    if selection.ids is None:
                        picked += conn.execute(
                            statement + " RETURNING seq, kind", [forget_id, *params]
                        ).fetchall()
                    else:
                        ids = list(dict.fromkeys(selection.ids))
                        for start in range(0, len(ids), _ID_CHUNK):
                            part = ids[start : start + _ID_CHUNK]
                            marks = ",".join("?" * len(part))
                            picked += conn.execute(
                                statement + f" AND item_id IN ({marks}) RETURNING seq, kind",
                                [forget_id, *params, *part],
                            ).fetchall()
                    counts: dict[str, int] = {}
                    for _, kind in picked:
                        counts[kind] = counts.get(kind, 0) + 1
                    conn.execute(
                        "UPDATE forgets SET counts = ? WHERE id = ?",
                        (json.dumps(counts, sort_keys=True), forget_id),
                    )
                    seqs = np.sort(np.fromiter((q for q, _ in picked), np.int64, len(picked)))
                    if seqs.size:
                        conn.execute("DELETE FROM checkpoint WHERE upto_seq >= ?", (int(seqs[0]),))
                    if purge:
                        self._purge_rows(conn, forget_id)
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: forget failed (nothing changed): {exc}") from exc
            for kind, n in counts.items():
                self._counts[kind] = self._counts.get(kind, 0) - n
        return ForgetOutcome(forget_id, counts, seqs, False, applied)

    @staticmethod
    def _purge_rows(conn: sqlite3.Connection, forget_id: int | None) -> int:
        """Blank the payload, row and source of tombstoned items (of one forget, or all); the count."""
        condition = "forgotten IS NOT NULL" if forget_id is None else "forgotten = ?"
        args: tuple = () if forget_id is None else (forget_id,)
        cur = conn.execute(
            f"UPDATE items SET payload = '', reduced = NULL, source = NULL WHERE {condition} "
            "AND payload != ''",
            args,
        )
        conn.execute(
            "UPDATE forgets SET purged_ns = ? WHERE purged_ns IS NULL"
            + ("" if forget_id is None else " AND id = ?"),
            (time.time_ns(), *args),
        )
        return int(cur.rowcount)

    def purge(self, forget_id: int | None = None) -> int:
        """Erase for good what tombstoned items said (of one forget, or of all of them).

        Their payload, constraint row and source are overwritten with SQLite's
        ``secure_delete`` on and the WAL is truncated afterwards, so the content is
        gone from the file.  Kept: each item's ``seq``, kind, id and receive time (a
        replay of the id stays a duplicate) and the ``forgets`` record.  Returns the
        number of items purged now.
        """
        with self._lock:
            conn = self._connection()
            try:
                conn.execute("PRAGMA secure_delete = ON")
                try:
                    with _transaction(conn):
                        n = self._purge_rows(conn, forget_id)
                finally:
                    conn.execute("PRAGMA secure_delete = OFF")
                conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: purge failed: {exc}") from exc
        return n

    def forgets(self) -> list[ForgetRecord]:
        """Every applied forget request, oldest first."""
        with self._lock:
            rows = (
                self._connection()
                .execute(
                    "SELECT id, request_id, applied_ns, requested_by, reason, selection, counts, "
                    "purged_ns FROM forgets ORDER BY id"
                )
                .fetchall()
            )
        return [
            ForgetRecord(
                int(r[0]), r[1], int(r[2]), r[3], r[4], json.loads(r[5]), json.loads(r[6]), r[7]
            )
            for r in rows
        ]

    # ------------------------------------------------------------------ reading
    def contains_id(self, item_id: str) -> bool:
        """Whether an item with this id is stored (a forgotten one too: its id stays taken)."""
        with self._lock:
            conn = self._connection()
            return (
                conn.execute("SELECT 1 FROM items WHERE item_id = ?", (item_id,)).fetchone()
                is not None
            )

    def count(self) -> int:
        """Number of stored items that count (tombstoned ones excluded)."""
        with self._lock:
            self._connection()
            return sum(self._counts.values())

    def counts_by_kind(self) -> dict[str, int]:
        """Number of stored items per kind (kept in memory, O(1))."""
        with self._lock:
            self._connection()
            return dict(self._counts)

    @property
    def last_seq(self) -> int:
        """Largest stored ``seq`` (0 for an empty store)."""
        with self._lock:
            return self._max_seq

    def _pages(
        self, columns: str, after_seq: int, batch: int, forgotten: bool = False
    ) -> Iterator[tuple]:
        """Raw ``items`` rows with ``seq > after_seq`` in ``seq`` order, fetched ``batch`` at a time.

        Tombstoned items are left out unless ``forgotten``.

        Keyset pagination; the lock is only held while fetching a batch, so
        appends may continue (and items appended meanwhile are picked up by
        later batches).
        """
        if batch < 1:
            raise ValueError("batch must be >= 1")
        where = "" if forgotten else "AND forgotten IS NULL"
        last = int(after_seq)
        while True:
            with self._lock:
                conn = self._connection()
                rows = conn.execute(
                    f"SELECT {columns} FROM items WHERE seq > ? {where} ORDER BY seq LIMIT ?",
                    (last, batch),
                ).fetchall()
            if not rows:
                return
            yield from rows
            last = rows[-1][0]
            if len(rows) < batch:
                return

    def iter_items(
        self, after_seq: int = 0, batch: int = 10_000, *, forgotten: bool = False
    ) -> Iterator[StoredItem]:
        """Stream stored items with ``seq > after_seq`` in ``seq`` order (paginated, see :meth:`_pages`).

        Tombstoned items are left out unless ``forgotten``.
        """
        for row in self._pages(
            "seq, kind, item_id, received_ns, payload, reduced", after_seq, batch, forgotten
        ):
            yield StoredItem(*row)

    def iter_export(self, batch: int = 10_000) -> Iterator[tuple[str, str, int]]:
        """Stream ``(kind, payload, received_ns)`` of the items that count, in ``seq`` order."""
        for _, kind, payload, received_ns in self._pages(
            "seq, kind, payload, received_ns", 0, batch
        ):
            yield kind, payload, received_ns

    def forgotten_ids(self) -> list[str]:
        """The ids of the tombstoned items (they stay taken: a replay of one is a duplicate)."""
        with self._lock:
            return [
                r[0]
                for r in self._connection().execute(
                    "SELECT item_id FROM items WHERE forgotten IS NOT NULL AND item_id IS NOT NULL"
                )
            ]

    def iter_rows(self, after_seq: int = 0, batch: int = 20_000) -> Iterator[tuple]:
        """Stream ``(seq, kind, item_id, reduced, source)`` tuples in ``seq`` order, without the payloads.

        For a restart that rebuilds from the stored constraint rows: the payload
        is most of each row's bytes, and :meth:`payloads` fetches it for the few
        items that need it.
        """
        return self._pages("seq, kind, item_id, reduced, source", after_seq, batch)

    def fill_reduced(self, rows: Iterable[tuple[int, bytes]]) -> int:
        """Store constraint rows for items that lack one (``(seq, reduced)`` pairs), in one transaction.

        Items that already carry a row are left alone.  Returns the number of items updated.
        """
        return self._update_reduced(
            "fill_reduced", "UPDATE items SET reduced = ? WHERE seq = ? AND reduced IS NULL", rows
        )

    def replace_reduced(self, rows: Iterable[tuple[int, bytes]]) -> int:
        """Overwrite the stored rows of items (``(seq, reduced)`` pairs), in one transaction.

        For an upgrade that changes what an item's row holds (version 3 stores a
        demonstration's steps instead of its feature count).  Returns the number of
        items updated.
        """
        return self._update_reduced(
            "replace_reduced", "UPDATE items SET reduced = ? WHERE seq = ?", rows
        )

    def _update_reduced(
        self, operation: str, statement: str, rows: Iterable[tuple[int, bytes]]
    ) -> int:
        """Run ``statement`` (parameters: reduced, seq) on ``(seq, reduced)`` pairs in one transaction.

        Parameters
        ----------
        operation : str
            The public method's name, for the error message.
        statement : str
            An ``UPDATE`` of the ``reduced`` column taking ``(reduced, seq)``.
        rows : iterable of (int, bytes)

        Returns
        -------
        int
            The number of items updated.

        Raises
        ------
        StoreError
            The update failed; nothing changed.
        """
        pairs = [(bytes(blob), int(seq)) for seq, blob in rows]
        if not pairs:
            return 0
        with self._lock:
            conn = self._connection()
            try:
                with _transaction(conn):
                    cur = conn.executemany(statement, pairs)
            except sqlite3.Error as exc:
                raise StoreError(
                    f"{self.path}: {operation} failed (nothing changed): {exc}"
                ) from exc
        return int(cur.rowcount)

    def payloads(self, seqs: Sequence[int], chunk: int = 500) -> dict[int, str]:
        """The stored JSON payloads of items ``seqs`` (``{seq: payload}``; missing items are absent)."""
        out: dict[int, str] = {}
        seqs = [int(q) for q in seqs]
        for start in range(0, len(seqs), chunk):
            part = seqs[start : start + chunk]
            marks = ",".join("?" * len(part))
            with self._lock:
                rows = (
                    self._connection()
                    .execute(f"SELECT seq, payload FROM items WHERE seq IN ({marks})", part)
                    .fetchall()
                )
            out.update(rows)
        return out

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(
        self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], upto_seq: int
    ) -> None:
        """Atomically replace the checkpoint with the given solver state.

        Parameters
        ----------
        arrays : mapping of str to ndarray
            Solver state (``theta``, ``eta``, multipliers, ``rho`` ...).  Object
            arrays are refused: checkpoints are loaded with ``allow_pickle=False``.
        meta : mapping
            JSON-serialisable description (iteration count, settings ...).
        upto_seq : int
            Last item ``seq`` folded into this state; must not exceed the store.
        """
        upto = int(upto_seq)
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
        meta_text = json.dumps(dict(meta), sort_keys=True)
        digest = hashlib.sha256(blob).hexdigest()
        with self._lock:
            conn = self._connection()
            if upto < 0 or upto > self._max_seq:
                raise ValueError(f"upto_seq {upto} outside the stored items [0, {self._max_seq}]")
            try:
                conn.execute(
                    "INSERT OR REPLACE INTO checkpoint(id, upto_seq, saved_ns, meta, blob, sha256) "
                    "VALUES (1, ?, ?, ?, ?, ?)",
                    (upto, time.time_ns(), meta_text, blob, digest),
                )
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: saving the checkpoint failed: {exc}") from exc

    def load_checkpoint(self) -> tuple[dict[str, np.ndarray], dict[str, Any], int] | None:
        """The latest checkpoint as ``(arrays, meta, upto_seq)``, or ``None``.

        A checkpoint that fails validation (hash, ``np.load``, JSON, or an
        ``upto_seq`` beyond the stored items) is ignored with a
        :class:`StoreWarning`: the items are the source of truth and the
        learner can always rebuild from them.
        """
        with self._lock:
            conn = self._connection()
            row = conn.execute(
                "SELECT upto_seq, meta, blob, sha256 FROM checkpoint WHERE id = 1"
            ).fetchone()
            max_seq = self._max_seq
        if row is None:
            return None
        upto, meta_text, blob, digest = row
        try:
            if not isinstance(blob, bytes) or hashlib.sha256(blob).hexdigest() != digest:
                raise ValueError("SHA-256 of the blob does not match")
            with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
                arrays = {name: npz[name] for name in npz.files}
            meta = json.loads(meta_text)
            if not isinstance(meta, dict):
                raise ValueError("meta is not a JSON object")
            upto = int(upto)
            if upto < 0 or upto > max_seq:
                raise ValueError(f"upto_seq {upto} beyond the stored items (last seq {max_seq})")
        except Exception as exc:
            warnings.warn(
                f"{self.path}: ignoring corrupt checkpoint ({exc}); learning will be rebuilt "
                "from the stored items",
                StoreWarning,
                stacklevel=2,
            )
            return None
        return arrays, meta, upto

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Close the connection (idempotent).  Committed data is already durable."""
        with self._lock:
            try:
                if self._conn is not None:
                    try:
                        self._conn.close()
                    finally:
                        self._conn = None
            finally:
                self._release_lock()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._conn is None

    def __enter__(self) -> FeedbackStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._conn is None else f"{sum(self._counts.values())} items"
        return f"FeedbackStore({str(self.path)!r}, {state})"
