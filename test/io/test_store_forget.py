"""Tombstones in the feedback store: selections, idempotent requests, purge, restarts and ``kill -9``."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from testkit import REPO, reap

from feedback_irl_ros.io.store import FeedbackStore, MDPSignature, Selection

SIG = MDPSignature(n_states=4, n_actions=2, n_features=4, horizon=3, digest="forget")
S = 1_000_000_000  # ns per second


def _fill(path: Path, n: int) -> None:
    """``n`` preferences ``p<i>`` received at second ``i``, source ``A`` for odd ``i``; two oracle values."""
    with FeedbackStore(path, SIG, synchronous="OFF") as st:
        st.append_many(
            ("preference", json.dumps({"i": i}), f"p{i}", i * S, None, "A" if i % 2 else "B")
            for i in range(n)
        )
        st.append_many(
            [("oracle", '{"o": 1}', "o1", 5 * S, None, "A"), ("oracle", "{}", None, 6 * S)]
        )


def test_each_selector_and_their_combination(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite3"
    _fill(path, 10)
    with FeedbackStore(path, SIG) as st:
        by_id = st.forget(Selection(ids=("p2", "o1", "missing")), reason="typo", requested_by="op")
        assert by_id.counts == {"preference": 1, "oracle": 1} and by_id.seqs.tolist() == [3, 11]
        by_time = st.forget(Selection(since=7, until=9))  # 7 <= received < 9
        assert by_time.counts == {"preference": 2}
        both = st.forget(Selection(source="A", until=5))  # p1, p3 (o1 is gone already)
        assert both.counts == {"preference": 2}
        by_source = st.forget(Selection(source="A"))  # p5, p9 are left of A
        assert by_source.counts == {"preference": 2}
        live = [it.item_id for it in st.iter_items()]
        assert live == ["p0", "p4", "p6", None]
        assert st.count() == 4 and st.counts_by_kind() == {"preference": 3, "oracle": 1}
        assert [r[2] for r in st.iter_rows()] == ["p0", "p4", "p6", None]
        assert sorted(st.forgotten_ids()) == sorted(
            ["p1", "p2", "p3", "p5", "p7", "p8", "p9", "o1"]
        )
        log = st.forgets()
        assert next(r.counts for r in log) == {"oracle": 1, "preference": 1}
        assert (log[0].reason, log[0].requested_by, log[0].selection) == (
            "typo",
            "op",
            {"ids": ["p2", "o1", "missing"]},
        )
        # a forgotten id stays taken: storing it again is a duplicate
        assert st.append("preference", "{}", "p2") is None and st.contains_id("p2")
    with pytest.raises(ValueError, match="empty one would forget all"):
        Selection()
    with pytest.raises(ValueError, match="until"):
        Selection(since=5, until=4)


def test_tombstones_survive_a_restart_and_a_request_applies_once(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite3"
    _fill(path, 6)
    with FeedbackStore(path, SIG) as st:
        first = st.forget(Selection(source="B"), request_id="req-1", reason="miscalibrated")
        assert first.total == 3 and not first.repeated
    with FeedbackStore(path, SIG) as st:
        assert st.count() == 5 and st.counts_by_kind()["preference"] == 3
        again = st.forget(Selection(source="B"), request_id="req-1")
        assert (
            again.repeated and again.forget_id == first.forget_id and again.counts == first.counts
        )
        assert len(st.forgets()) == 1


def test_a_checkpoint_that_covers_a_forgotten_item_is_dropped(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite3"
    _fill(path, 6)
    with FeedbackStore(path, SIG) as st:
        st.save_checkpoint({"theta": np.zeros(2)}, {}, upto_seq=4)
        st.forget(Selection(ids=("p5",)))  # seq 6, after the checkpoint: it stays
        assert st.load_checkpoint() is not None
        st.forget(Selection(ids=("p3",)))  # seq 4: its multipliers include it
        assert st.load_checkpoint() is None


def test_purge_erases_the_content_and_keeps_the_record(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite3"
    _fill(path, 4)
    with FeedbackStore(path, SIG) as st:
        out = st.forget(Selection(ids=("o1",)), purge=True, reason="privacy")
        assert out.total == 1
        assert st.forgets()[0].purged_ns is not None
        st.forget(Selection(ids=("p1",)))
        assert st.purge() == 1  # the one not purged yet
        assert st.append("oracle", "{}", "o1") is None  # still a duplicate
    raw = (
        path.read_bytes() + Path(f"{path}-wal").read_bytes()
        if Path(f"{path}-wal").exists()
        else path.read_bytes()
    )
    assert b'{"o": 1}' not in raw and b'{"i": 1}' not in raw
    assert b'{"i": 2}' in raw
    with sqlite3.connect(path) as db:
        rows = db.execute(
            "SELECT item_id, payload, reduced, source FROM items WHERE forgotten IS NOT NULL"
        ).fetchall()
    assert sorted(rows) == [("o1", "", None, None), ("p1", "", None, None)]


def test_an_old_store_is_migrated(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite3"
    _fill(path, 3)
    with sqlite3.connect(path) as db:  # back to the version-3 layout
        db.execute("DROP TABLE forgets")
        db.execute("ALTER TABLE items DROP COLUMN forgotten")
        db.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
    with FeedbackStore(path, SIG) as st:
        assert st.upgraded_from == 3 and st.count() == 5
        assert st.forget(Selection(ids=("p0",))).total == 1 and st.count() == 4


def test_a_version_4_store_gets_the_source_index(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite3"
    _fill(path, 3)
    with sqlite3.connect(path) as db:  # back to the version-4 layout
        db.execute("DROP INDEX items_source")
        db.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")
    with FeedbackStore(path, SIG) as st:
        assert st.upgraded_from == 4
        assert st.forget(Selection(source="A")).total == 2  # p1, o1
    with sqlite3.connect(path) as db:
        plan = db.execute(
            "EXPLAIN QUERY PLAN UPDATE items SET forgotten = 1 WHERE forgotten IS NULL AND source = ?",
            ("A",),
        ).fetchall()
        version = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0]
    assert version == "5"
    assert any("items_source" in str(row[-1]) for row in plan), plan


@pytest.mark.parametrize(
    "selection, index",
    [
        (Selection(source="A"), "items_source"),
        (Selection(ids=tuple(f"p{i}" for i in range(20)), source="A"), "items_item_id"),
        (Selection(source="A", since=1.0, until=2.0), "items_received"),
    ],
)
def test_each_selection_uses_the_index_of_its_narrowest_criterion(
    tmp_path: Path, selection: Selection, index: str
) -> None:
    """With ids or a time range beside a source, the source's index is not used: SQLite has no
    statistics, and took it for 10 ids of a source of a million items (0.6 s instead of 0)."""
    path = tmp_path / "s.sqlite3"
    _fill(path, 3)
    where, params = selection.sql_where()
    if selection.ids is not None:
        where += f" AND item_id IN ({','.join('?' * len(selection.ids))})"
        params = [*params, *selection.ids]
    with sqlite3.connect(path) as db:
        plan = db.execute(
            f"EXPLAIN QUERY PLAN UPDATE items SET forgotten = 1 WHERE {where}", params
        ).fetchall()
    assert any(index in str(row[-1]) for row in plan), plan


CHILD = """
import sys
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature, Selection
sig = MDPSignature(4, 2, 4, 3, "forget")
st = FeedbackStore(sys.argv[1], sig, verify=False)
print("go", flush=True)
out = st.forget(Selection(source="A"), request_id="crash", reason="kill -9 test")
print("done", out.total, flush=True)
"""


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.05, 0.15, 0.4, 2.0])
def test_kill_9_during_a_forget_applies_it_entirely_or_not_at_all(
    tmp_path: Path, delay: float
) -> None:
    """The child is killed at some point of one large forget; the store then holds it once or not at all,
    and re-sending the request (same ``request_id``) leaves it applied exactly once."""
    path = tmp_path / "crash.sqlite3"
    n = 200_000
    _fill(path, n)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        assert proc.stdout.readline().split() == [b"go"]
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        rest = proc.stdout.read().decode()
    finally:
        reap(proc)
    n_a = n // 2 + 1  # odd preferences and o1
    with FeedbackStore(path, SIG) as st:
        applied = len(st.forgets())
        assert applied in (0, 1)
        if "done" in rest:
            assert applied == 1
        assert st.count() == n + 2 - applied * n_a
        assert len(st.forgotten_ids()) == applied * n_a
        again = st.forget(Selection(source="A"), request_id="crash")
        assert again.repeated == bool(applied)
        assert len(st.forgets()) == 1 and st.count() == n + 2 - n_a
        assert sum(1 for _ in st.iter_rows()) == n + 2 - n_a
