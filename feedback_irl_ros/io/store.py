"""Durable, append-only feedback store in SQLite (WAL mode).

A robot learns for months.  Every accepted feedback item is committed here
*before* it counts for learning, so a crash, ``kill -9`` or power cut never
loses an acknowledged item: after a restart the learner replays the store
(optionally starting from the latest solver checkpoint) and continues.

The tables and their migrations are in :mod:`.store_schema`.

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

import sqlite3
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .store_checkpoint import decode_checkpoint, encode_checkpoint
from .store_errors import (
    StoreCorruptError,
    StoreError,
    StoreLockedError,
    StoreMismatchError,
    StoreWarning,
)
from .store_forget import (
    ForgetOutcome,
    ForgetRecord,
    Selection,
    apply_forget,
    forget_records,
    purge_rows,
)
from .store_lock import LockHeld, StoreLock
from .store_paths import (
    STORE_FILE_NAME,
    data_directory,
    default_store_path,
    legacy_default_store_path,
)
from .store_schema import (
    REQUIRED_TABLES,
    SCHEMA_SQL,
    SCHEMA_VERSION,
    SIGNATURE_FIELDS,
    MDPSignature,
    StoredItem,
    check_sqlite_header,
    migrate,
    stored_signature,
    transaction,
)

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


_SYNCHRONOUS_MODES = ("OFF", "NORMAL", "FULL", "EXTRA")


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
                check_sqlite_header(self.path)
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
            missing = [t for t in REQUIRED_TABLES if t not in tables]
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
        with transaction(conn):
            for stmt in SCHEMA_SQL.strip().split(";"):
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
        missing = [k for k in ("schema_version", *SIGNATURE_FIELDS) if k not in meta]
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
        migrate(conn, version)
        expected = self.signature.as_meta()
        diffs = [
            f"{name}: stored {meta[name]}, current {expected[name]}"
            for name in SIGNATURE_FIELDS
            if meta[name] != expected[name]
        ]
        if diffs:
            raise StoreMismatchError(
                f"{self.path}: feedback store was written for a different MDP ({'; '.join(diffs)}). "
                "Use another store path for this MDP, or move the old store away to start over."
            )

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
                with transaction(conn):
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
        with self._lock:
            conn = self._connection()
            try:
                with transaction(conn):
                    outcome = apply_forget(
                        conn,
                        selection,
                        reason=reason,
                        requested_by=requested_by,
                        request_id=request_id,
                        applied_ns=applied,
                        purge=purge,
                    )
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: forget failed (nothing changed): {exc}") from exc
            if not outcome.repeated:
                for kind, n in outcome.counts.items():
                    self._counts[kind] = self._counts.get(kind, 0) - n
        return outcome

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
                    with transaction(conn):
                        n = purge_rows(conn, forget_id)
                finally:
                    conn.execute("PRAGMA secure_delete = OFF")
                conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: purge failed: {exc}") from exc
        return n

    def forgets(self) -> list[ForgetRecord]:
        """Every applied forget request, oldest first."""
        with self._lock:
            return forget_records(self._connection())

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
                with transaction(conn):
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
        blob, meta_text, digest = encode_checkpoint(arrays, meta)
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
            arrays, meta = decode_checkpoint(blob, meta_text, digest)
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
