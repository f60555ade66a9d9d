"""A learner restart rebuilds its feedback set from the stored constraint rows, without parsing.

A restart must rebuild exactly the feedback set the node had: the same rows,
values, norms, demonstration sum and ids, whether the items carry their
constraint row (this version), lack it (a version-1 store, migrated on open), or
carry a damaged one (the payload is parsed instead).  The first restart of a
version-1 store also stores the rows it had to parse, so the next one parses nothing.
The rows' encoding and bulk append are tested in ``test/io/test_reduced_rows.py``.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from testkit import assert_same_feedback

from feedback_irl_ros.core import FeedbackSet, gridworld
from feedback_irl_ros.core.feedback import KINDS
from feedback_irl_ros.io.messages import parse_message
from feedback_irl_ros.io.reduced import (
    encode_row,
)
from feedback_irl_ros.io.store import SCHEMA_VERSION, FeedbackStore, MDPSignature
from feedback_irl_ros.learner import LearnerCore
from feedback_irl_ros.learner import reload as learner_reload
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward


@pytest.fixture(scope="module")
def grid():  # overrides test/conftest.py's; ``texts`` come from there
    return gridworld(5)


def _ingest_all(core: LearnerCore, texts: dict[str, list[str]]) -> None:
    for kind in KINDS:
        report = core.ingest(kind, [(t, 0) for t in texts[kind]])
        assert report.accepted == len(texts[kind])


def test_restart_rebuilds_the_feedback_set_from_stored_rows(grid, texts, tmp_path, monkeypatch):
    path, sig = tmp_path / "fb.sqlite3", MDPSignature.from_mdp(grid)
    core = LearnerCore(grid, store=FeedbackStore(path, sig))
    core.reload()
    _ingest_all(core, texts)
    before = core._feedback.snapshot()
    core.close()
    with sqlite3.connect(path) as conn:  # every accepted item carries its row
        assert conn.execute("SELECT COUNT(*) FROM items WHERE reduced IS NULL").fetchone()[0] == 0

    def no_parsing(*args, **kwargs):
        raise AssertionError("a stored row was not used: the payload was parsed")

    monkeypatch.setattr(learner_reload, "parse_stored_message", no_parsing)
    again = LearnerCore(grid, store=FeedbackStore(path, sig))
    report = again.reload()
    assert report.items == 100 and report.skipped == 0
    assert_same_feedback(before, again._feedback)
    again.close()


def test_damaged_rows_fall_back_to_the_payload(grid, texts, tmp_path):
    path, sig = tmp_path / "fb.sqlite3", MDPSignature.from_mdp(grid)
    core = LearnerCore(grid, store=FeedbackStore(path, sig))
    _ingest_all(core, texts)
    before = core._feedback.snapshot()
    core.close()
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE items SET reduced = X'0102' WHERE seq % 7 = 0")  # wrong length
        conn.execute(
            "UPDATE items SET reduced = ? WHERE seq % 11 = 0",  # decodes, fails the check
            (encode_row(np.array([10_000], np.int32), np.ones(1), 0.0),),
        )
        conn.execute("UPDATE items SET reduced = NULL WHERE seq % 13 = 0")
    again = LearnerCore(grid, store=FeedbackStore(path, sig))
    report = again.reload()
    assert report.items == 100 and report.skipped == 0
    assert_same_feedback(before, again._feedback)
    again.close()


_V1_ITEMS = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE items (seq INTEGER PRIMARY KEY, kind TEXT NOT NULL, item_id TEXT, received_ns INTEGER NOT NULL,
                    payload TEXT NOT NULL);
CREATE UNIQUE INDEX items_item_id ON items(item_id);
CREATE TABLE checkpoint (id INTEGER PRIMARY KEY CHECK (id = 1), upto_seq INTEGER NOT NULL,
                         saved_ns INTEGER NOT NULL, meta TEXT NOT NULL, blob BLOB NOT NULL, sha256 TEXT NOT NULL);
"""


def _write_v1_store(path: Path, grid, texts: dict[str, list[str]]) -> None:
    with sqlite3.connect(path) as conn:
        conn.executescript(_V1_ITEMS)
        meta = {"schema_version": "1", "created_ns": "0", **MDPSignature.from_mdp(grid).as_meta()}
        conn.executemany("INSERT INTO meta(key, value) VALUES (?, ?)", meta.items())
        for kind in KINDS:
            for t in texts[kind]:
                conn.execute(
                    "INSERT INTO items(kind, item_id, received_ns, payload) VALUES (?, ?, 0, ?)",
                    (kind, json.loads(t)["id"], t),
                )


def test_a_version_1_store_is_migrated_and_reloads_from_payloads(
    grid, texts, tmp_path, monkeypatch
):
    path, sig = tmp_path / "v1.sqlite3", MDPSignature.from_mdp(grid)
    _write_v1_store(path, grid, texts)
    expected = FeedbackSet(grid.n_features)
    for kind in KINDS:
        expected.extend(parse_message(kind, t, grid).item for t in texts[kind])
    core = LearnerCore(grid, store=FeedbackStore(path, sig))
    report = core.reload()
    assert report.items == 100 and report.skipped == 0
    assert_same_feedback(expected, core._feedback)
    gen = FeedbackGenerator(grid, true_reward(grid, 4), np.random.default_rng(4), source="new")
    assert core.ingest("oracle", [(t, 0) for t in gen.make("oracle", 3)]).accepted == 3
    core.close()
    with sqlite3.connect(path) as conn:
        version = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0]
        nulls = conn.execute("SELECT COUNT(*) FROM items WHERE reduced IS NULL").fetchone()[0]
    # migrated, and the first restart stored the old items' rows: the next one parses nothing
    assert version == str(SCHEMA_VERSION) and nulls == 0
    monkeypatch.setattr(
        learner_reload, "parse_stored_message", lambda *a, **k: pytest.fail("parsed a payload")
    )
    again = LearnerCore(grid, store=FeedbackStore(path, sig))
    assert again.reload().items == 103
    assert again._feedback.counts_by_kind() == {**expected.counts_by_kind(), "oracle": 25 + 3}
    again.close()
