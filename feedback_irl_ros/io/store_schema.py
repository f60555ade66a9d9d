"""The on-disk layout of a feedback store: its SQL schema, its MDP binding and its migrations.

This module creates the tables, checks that a file is such a store, and brings an
older layout up to :data:`SCHEMA_VERSION`.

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
    One row per applied forget request (:meth:`.store.FeedbackStore.forget`): when, who
    asked, why, the selection as JSON, how many items of each kind it tombstoned,
    its ``request_id`` (a repeated request is applied once) and whether the
    items were purged.  ``items.forgotten`` names the forget that tombstoned an
    item (NULL while it counts); a tombstoned item keeps its ``item_id``, so a
    replay of it stays a duplicate.
``checkpoint``
    At most one row: the latest solver state as one ``np.savez`` blob plus
    JSON meta, its SHA-256 and ``upto_seq`` (the last item folded into it).
"""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .store_errors import StoreCorruptError, StoreError

__all__ = [
    "REQUIRED_TABLES",
    "SCHEMA_SQL",
    "SCHEMA_VERSION",
    "SIGNATURE_FIELDS",
    "MDPSignature",
    "StoredItem",
    "check_sqlite_header",
    "migrate",
    "stored_signature",
    "transaction",
]

#: Version of the on-disk layout written by this module (2 added ``items.reduced``, 3 ``items.source``,
#: 4 ``items.forgotten`` and the ``forgets`` table; 5 an index of ``items.source``; older stores are
#: migrated on open: version-1 items keep ``reduced = NULL``, the ``source`` of version-2 items is read
#: from their payloads once).
SCHEMA_VERSION = 5

_SQLITE_MAGIC = b"SQLite format 3\x00"
SIGNATURE_FIELDS = ("n_states", "n_actions", "n_features", "horizon", "digest")
REQUIRED_TABLES = ("meta", "items", "checkpoint")

SCHEMA_SQL = """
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
CREATE INDEX items_source ON items(source);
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
def transaction(conn: sqlite3.Connection) -> Iterator[None]:
    """``BEGIN IMMEDIATE`` ... ``COMMIT``, or ``ROLLBACK`` and re-raise on any exception."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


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
        return {name: str(getattr(self, name)) for name in SIGNATURE_FIELDS}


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
    check_sqlite_header(path)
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


def check_sqlite_header(path: Path) -> None:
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


def migrate(conn: sqlite3.Connection, version: int) -> None:
    """Bring a store of schema ``version`` up to :data:`SCHEMA_VERSION`, one transaction per step."""
    steps = {2: _migrate_to_2, 3: _migrate_to_3, 4: _migrate_to_4, 5: _migrate_to_5}
    for target in range(version + 1, SCHEMA_VERSION + 1):
        steps[target](conn)


def _migrate_to_2(conn: sqlite3.Connection) -> None:
    """Add ``items.reduced`` (NULL for the items already stored)."""
    columns = {r[1] for r in conn.execute("PRAGMA table_info(items)")}
    with transaction(conn):
        if "reduced" not in columns:
            conn.execute("ALTER TABLE items ADD COLUMN reduced BLOB")
        conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")


def _migrate_to_3(conn: sqlite3.Connection) -> None:
    """Add ``items.source``, filled from the stored payloads.

    The probabilistic model learns each source's noise, and a restart reads the
    source beside the constraint row instead of parsing every payload again.
    """
    columns = {r[1] for r in conn.execute("PRAGMA table_info(items)")}
    with transaction(conn):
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


def _migrate_to_4(conn: sqlite3.Connection) -> None:
    """Add ``items.forgotten`` (NULL: every stored item counts), the ``forgets`` table and an index
    of the receive times."""
    columns = {r[1] for r in conn.execute("PRAGMA table_info(items)")}
    with transaction(conn):
        if "forgotten" not in columns:
            conn.execute("ALTER TABLE items ADD COLUMN forgotten INTEGER")
        forgets = SCHEMA_SQL[SCHEMA_SQL.index("CREATE TABLE forgets") :].split(";")[0]
        conn.execute(forgets.replace("CREATE TABLE", "CREATE TABLE IF NOT EXISTS"))
        # a received-time range selects by it (a full scan took 0.56 s at 1,000,000 items)
        conn.execute("CREATE INDEX IF NOT EXISTS items_received ON items(received_ns)")
        conn.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")


def _migrate_to_5(conn: sqlite3.Connection) -> None:
    """Add an index of ``items.source``: a forget by source reads that source's rows, not every row
    (built once, on the first open after the upgrade; docs/decisions/009)."""
    with transaction(conn):
        conn.execute("CREATE INDEX IF NOT EXISTS items_source ON items(source)")
        conn.execute("UPDATE meta SET value = '5' WHERE key = 'schema_version'")
