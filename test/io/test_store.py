"""Tests of the durable feedback store, including a real ``kill -9`` crash test."""

from __future__ import annotations

import json
import os
import selectors
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from testkit import reap, run_benchmark_quick, run_python

from feedback_irl_ros.io.store import (
    FeedbackStore,
    MDPSignature,
    StoreCorruptError,
    StoredItem,
    StoreError,
    StoreLockedError,
    StoreMismatchError,
    StoreWarning,
    data_directory,
    default_store_path,
    legacy_default_store_path,
)
from feedback_irl_ros.io.store_lock import lock_path

REPO = Path(__file__).resolve().parents[2]
SIG = MDPSignature(n_states=25, n_actions=5, n_features=25, horizon=20, digest="0123456789abcdef")


def payload(i: int) -> str:
    return json.dumps(
        {
            "id": f"p{i}",
            "preferred": {"states": list(range(i % 7, i % 7 + 20))},
            "rejected": {"states": list(range(20))},
        }
    )


@pytest.fixture
def store_path(tmp_path: Path) -> Path:
    return tmp_path / "sub" / "feedback.sqlite3"


def fill(path: Path, n: int) -> None:
    with FeedbackStore(path, SIG, synchronous="NORMAL") as st:
        st.append_many([("preference", payload(i), f"p{i}", i) for i in range(n)])


# --------------------------------------------------------------------------- basics
def test_round_trip_and_reopen(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG) as st:
        assert st.count() == 0 and st.counts_by_kind() == {}
        s1 = st.append("preference", payload(1), "p1", 111)
        s2 = st.append("oracle", '{"reward": 1.5}')
        s3 = st.append("star_rating", '{"stars": 4}', "r1")
        assert (s1, s2, s3) == (1, 2, 3)
        assert st.last_seq == 3
    with FeedbackStore(store_path, SIG) as st:
        items = list(st.iter_items())
        assert [i.seq for i in items] == [1, 2, 3]
        assert items[0] == StoredItem(1, "preference", "p1", 111, payload(1))
        assert items[1].item_id is None and items[1].payload == '{"reward": 1.5}'
        assert items[1].received_ns > 1_600_000_000 * 10**9  # defaulted to "now"
        assert st.count() == 3
        assert st.counts_by_kind() == {"preference": 1, "oracle": 1, "star_rating": 1}
        assert st.append("demonstration", "{}") == 4  # seq continues after reopen


def test_iter_items_streams_in_batches_after_seq(store_path: Path) -> None:
    fill(store_path, 257)
    with FeedbackStore(store_path, SIG) as st:
        seqs = [it.seq for it in st.iter_items(after_seq=100, batch=16)]
        assert seqs == list(range(101, 258))
        assert [it.payload for it in st.iter_items(batch=1000)][:3] == [
            payload(0),
            payload(1),
            payload(2),
        ]
        assert list(st.iter_items(after_seq=257)) == []
        with pytest.raises(ValueError):
            next(st.iter_items(batch=0))


def test_idempotent_ids(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG) as st:
        assert st.append("preference", payload(1), "dup") == 1
        assert st.append("preference", payload(2), "dup") is None  # first payload wins
        assert st.append("oracle", "{}", None) == 2  # NULL ids never collide
        assert st.append("oracle", "{}", None) == 3
        assert st.contains_id("dup") and not st.contains_id("nope")
        assert st.count() == 3
        assert st.counts_by_kind() == {"preference": 1, "oracle": 2}
    with FeedbackStore(store_path, SIG) as st:
        assert st.append("preference", payload(3), "dup") is None  # also after reopen
        assert next(i.payload for i in st.iter_items()) == payload(1)


def test_append_many(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG) as st:
        st.append("preference", "{}", "a")
        out = st.append_many(
            [
                ("preference", "{}", "a", 1),  # already stored
                ("oracle", "{}", "b", 2),
                ("oracle", "{}", "b", 3),  # duplicate inside the burst
                ("star_rating", "{}", None, 4),
                ("demonstration", "{}"),
            ]
        )  # short form
        assert out == [None, 2, None, 3, 4]
        assert st.append_many([]) == []
        assert st.counts_by_kind() == {
            "preference": 1,
            "oracle": 1,
            "star_rating": 1,
            "demonstration": 1,
        }
        # a bad row aborts the whole burst before anything is written
        with pytest.raises(TypeError):
            st.append_many([("oracle", "{}", "c", 5), ("oracle", b"bytes", "d", 6)])
        assert not st.contains_id("c") and st.count() == 4


def test_argument_validation(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG) as st:
        with pytest.raises(ValueError):
            st.append("", "{}")
        with pytest.raises(TypeError):
            st.append("oracle", {"not": "text"})  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            st.append("oracle", "{}", "")
        with pytest.raises(TypeError):
            st.append("oracle", "{}", None, 1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        FeedbackStore(store_path, SIG, synchronous="SOMETIMES")


def test_closed_store_raises(store_path: Path) -> None:
    st = FeedbackStore(store_path, SIG)
    st.close()
    st.close()  # idempotent
    assert st.closed
    with pytest.raises(StoreError, match="closed"):
        st.append("oracle", "{}")
    with pytest.raises(StoreError):
        st.count()


def test_concurrent_appends_from_threads(store_path: Path) -> None:
    n_threads, per_thread = 8, 150
    seqs: list[int] = []
    lock = threading.Lock()
    errors: list[BaseException] = []
    with FeedbackStore(store_path, SIG, synchronous="NORMAL") as st:

        def worker(t: int) -> None:
            try:
                for i in range(per_thread):
                    s = st.append("preference", payload(i), f"t{t}-{i}")
                    st.append("preference", payload(i), f"t{t}-{i}")  # duplicate: None
                    with lock:
                        seqs.append(s)
            except BaseException as exc:  # pragma: no cover - reported below
                errors.append(exc)

        threads = [threading.Thread(target=worker, args=(t,)) for t in range(n_threads)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=60)
            assert not th.is_alive()
        assert not errors
        assert sorted(seqs) == list(range(1, n_threads * per_thread + 1))
        assert st.count() == n_threads * per_thread


def test_default_store_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    data = tmp_path / "feedback_irl_ros"
    assert data_directory() == data
    assert legacy_default_store_path() == data / "feedback.sqlite3"
    # one directory per fully qualified node name
    assert default_store_path("/feedback_irl") == data / "feedback_irl" / "feedback.sqlite3"
    assert (
        default_store_path("/robot1/feedback_irl")
        == data / "robot1" / "feedback_irl" / "feedback.sqlite3"
    )
    assert default_store_path("/a/b/_c2") == data / "a" / "b" / "_c2" / "feedback.sqlite3"
    for bad in ("feedback_irl", "/", "/a//b", "/../x", "/a/.", "/2a", "/a b", "/a/b.c", "/é"):
        with pytest.raises(ValueError, match="fully qualified"):
            default_store_path(bad)
    monkeypatch.setenv("XDG_DATA_HOME", "relative/ignored")
    assert data_directory() == Path.home() / ".local" / "share" / "feedback_irl_ros"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert data_directory() == Path.home() / ".local" / "share" / "feedback_irl_ros"


# --------------------------------------------------------------------------- one learner per store
def test_an_open_store_is_refused_to_a_second_opener(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG, owner="/r1/feedback_irl") as first:
        with pytest.raises(StoreLockedError) as refused:
            FeedbackStore(store_path, SIG, owner="/r2/feedback_irl")
        assert f"in use by /r1/feedback_irl (pid {os.getpid()})" in str(refused.value)
        assert str(store_path) in str(refused.value)
        assert first.append("oracle", "{}") == 1  # the holder is untouched
    # closed: free again, and the refused attempt left nothing behind
    with FeedbackStore(store_path, SIG) as again:
        assert again.count() == 1
    assert lock_path(store_path).exists()  # kept: removing it would race with a new opener


def test_a_store_that_fails_to_open_releases_its_lock(store_path: Path) -> None:
    FeedbackStore(store_path, SIG).close()
    with pytest.raises(StoreMismatchError):
        FeedbackStore(store_path, MDPSignature(9, 5, 25, 20, "x"))
    FeedbackStore(store_path, SIG).close()  # not held by the failed attempt


def test_a_file_system_without_locks_only_warns(
    store_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    from feedback_irl_ros.io import store_lock

    def no_locks(fd: int, operation: int) -> None:
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(store_lock.fcntl, "flock", no_locks)
    with pytest.warns(StoreWarning, match="cannot lock"), FeedbackStore(store_path, SIG) as st:
        assert st.append("oracle", "{}") == 1


def test_wal_mode_and_synchronous(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG):
        pass
    with FeedbackStore(store_path, SIG, synchronous="normal") as st:
        assert st.synchronous == "NORMAL"
    con = sqlite3.connect(store_path)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    con.close()


# --------------------------------------------------------------------------- MDP mismatch
@pytest.mark.parametrize(
    "field,value",
    [
        ("n_states", 36),
        ("n_actions", 4),
        ("n_features", 7),
        ("horizon", 30),
        ("digest", "ffffffffffffffff"),
    ],
)
def test_mdp_mismatch_is_refused_naming_the_field(
    store_path: Path, field: str, value: object
) -> None:
    with FeedbackStore(store_path, SIG) as st:
        st.append("oracle", "{}")
    other = MDPSignature(**{**SIG.__dict__, field: value})
    with pytest.raises(StoreMismatchError) as info:
        FeedbackStore(store_path, other)
    msg = str(info.value)
    assert (
        field in msg
        and str(getattr(SIG, field)) in msg
        and str(value) in msg
        and str(store_path) in msg
    )
    for f in ("n_states", "n_actions", "n_features", "horizon", "digest"):
        if f != field:
            assert f"{f}:" not in msg
    with FeedbackStore(store_path, SIG) as st:  # the store itself is untouched
        assert st.count() == 1


def test_mismatch_lists_several_fields(store_path: Path) -> None:
    FeedbackStore(store_path, SIG).close()
    with pytest.raises(
        StoreMismatchError, match=r"n_states: stored 25, current 9.*digest: stored"
    ):
        FeedbackStore(store_path, MDPSignature(9, 5, 25, 20, "x"))


def test_signature_from_mdp() -> None:
    class Fake:
        n_states, n_actions, n_features, horizon = 3, 2, 4, 5

        def signature(self) -> str:
            return "feedcafe"

    assert MDPSignature.from_mdp(Fake()) == MDPSignature(3, 2, 4, 5, "feedcafe")
    from feedback_irl_ros.core.gridworld import gridworld

    mdp = gridworld(5)
    sig = MDPSignature.from_mdp(mdp)
    assert (sig.n_states, sig.n_actions, sig.horizon, sig.digest) == (
        25,
        mdp.n_actions,
        20,
        mdp.signature(),
    )


# --------------------------------------------------------------------------- corruption
def assert_refused_as_corrupt(path: Path, match: str | None = None) -> None:
    """Opening ``path`` raises StoreCorruptError (matching ``match``), which names the file."""
    with pytest.raises(StoreCorruptError, match=match) as info:
        FeedbackStore(path, SIG)
    assert str(path) in str(info.value)


def test_random_bytes_file_is_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "random.sqlite3"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    assert_refused_as_corrupt(path, match="not an SQLite database")


def test_truncated_database_is_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "trunc.sqlite3"
    fill(path, 3000)  # ~1.5 MB, checkpointed into the main file on close
    assert not Path(f"{path}-wal").exists()
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        fh.truncate(size // 2)
    assert_refused_as_corrupt(path, match="truncated")


def test_truncated_at_odd_offset_is_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "trunc2.sqlite3"
    fill(path, 500)
    with open(path, "r+b") as fh:
        fh.truncate(path.stat().st_size - 1234)
    assert_refused_as_corrupt(path)


def test_overwritten_header_is_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "header.sqlite3"
    fill(path, 200)
    with open(path, "r+b") as fh:
        fh.write(b"\xde\xad\xbe\xef" * 25)
    assert_refused_as_corrupt(path)


def test_garbage_page_fails_quick_check(tmp_path: Path) -> None:
    path = tmp_path / "page.sqlite3"
    fill(path, 2000)
    with open(path, "r+b") as fh:
        page = int.from_bytes(fh.read(18)[16:18], "big")
        fh.seek(page * 40)
        fh.write(np.random.default_rng(1).integers(0, 256, page * 4, dtype=np.uint8).tobytes())
    assert_refused_as_corrupt(path)


def test_pending_wal_is_recovered_not_called_truncated(tmp_path: Path) -> None:
    # A crash-consistent snapshot of a live store: the items are only in the WAL.  Pretend a crash
    # in the middle of a checkpoint already wrote page 1 (declaring more pages) into the main file.
    live, snap = tmp_path / "live.sqlite3", tmp_path / "snap.sqlite3"
    with FeedbackStore(live, SIG) as st:
        st.append_many([("preference", payload(i), f"p{i}", i) for i in range(3000)])
        assert Path(f"{live}-wal").stat().st_size > live.stat().st_size
        snap.write_bytes(live.read_bytes())
        Path(f"{snap}-wal").write_bytes(Path(f"{live}-wal").read_bytes())
    with open(snap, "r+b") as fh:
        fh.seek(28)
        n_pages = int.from_bytes(fh.read(4), "big")
        fh.seek(28)
        fh.write((n_pages + 500).to_bytes(4, "big"))
    with FeedbackStore(snap, SIG) as st:
        assert st.count() == 3000
        assert [it.item_id for it in st.iter_items()][-1] == "p2999"


def test_foreign_sqlite_database_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.sqlite3"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE photos (id INTEGER PRIMARY KEY, name TEXT)")
    con.commit()
    con.close()
    with pytest.raises(StoreCorruptError, match="missing table"):
        FeedbackStore(path, SIG)


def test_empty_file_becomes_a_new_store(tmp_path: Path) -> None:
    path = tmp_path / "empty.sqlite3"
    path.touch()
    with FeedbackStore(path, SIG) as st:
        assert st.append("oracle", "{}") == 1


def test_directory_path_is_refused(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="not a regular file"):
        FeedbackStore(tmp_path, SIG)


# --------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_and_latest_wins(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG) as st:
        assert st.load_checkpoint() is None
        st.append_many([("preference", payload(i), f"p{i}", i) for i in range(10)])
        theta = np.linspace(-1, 1, 25)
        mult = np.arange(12, dtype=np.float32).reshape(3, 4)
        st.save_checkpoint(
            {"theta": theta, "multipliers": mult, "rho": np.float64(2.5)},
            {"iterations": 17, "converged": True, "gap": 1e-9},
            upto_seq=7,
        )
        arrays, meta, upto = st.load_checkpoint()
        assert upto == 7 and meta == {"iterations": 17, "converged": True, "gap": 1e-9}
        np.testing.assert_array_equal(arrays["theta"], theta)
        assert arrays["multipliers"].dtype == np.float32 and arrays["multipliers"].shape == (3, 4)
        assert float(arrays["rho"]) == 2.5

        st.save_checkpoint({"theta": theta * 2}, {"iterations": 18}, upto_seq=10)
    with FeedbackStore(store_path, SIG) as st:
        arrays, meta, upto = st.load_checkpoint()
        assert upto == 10 and meta == {"iterations": 18} and set(arrays) == {"theta"}
        np.testing.assert_array_equal(arrays["theta"], theta * 2)
    con = sqlite3.connect(store_path)
    assert (
        con.execute("SELECT COUNT(*) FROM checkpoint").fetchone()[0] == 1
    )  # only the latest is kept
    con.close()


def test_checkpoint_validation(store_path: Path) -> None:
    with FeedbackStore(store_path, SIG) as st:
        st.append("oracle", "{}")
        with pytest.raises(ValueError, match="upto_seq"):
            st.save_checkpoint({"theta": np.zeros(2)}, {}, upto_seq=2)
        with pytest.raises(TypeError, match="object"):
            st.save_checkpoint({"bad": np.array([{}, 1], dtype=object)}, {}, upto_seq=1)
        with pytest.raises(TypeError):
            st.save_checkpoint({"theta": np.zeros(2)}, {"f": object()}, upto_seq=1)
        assert st.load_checkpoint() is None


@pytest.mark.parametrize("damage", ["blob", "hash", "meta"])
def test_corrupt_checkpoint_is_ignored_with_warning(store_path: Path, damage: str) -> None:
    with FeedbackStore(store_path, SIG) as st:
        st.append("oracle", "{}")
        st.save_checkpoint({"theta": np.arange(100.0)}, {"it": 1}, upto_seq=1)
    con = sqlite3.connect(store_path)
    if damage == "blob":
        blob = bytearray(con.execute("SELECT blob FROM checkpoint").fetchone()[0])
        blob[len(blob) // 2] ^= 0xFF
        con.execute("UPDATE checkpoint SET blob = ?", (bytes(blob),))
    elif damage == "hash":
        con.execute("UPDATE checkpoint SET sha256 = 'x'")
    else:
        con.execute("UPDATE checkpoint SET meta = '{not json'")
    con.commit()
    con.close()
    with FeedbackStore(store_path, SIG) as st:
        with pytest.warns(StoreWarning, match="checkpoint"):
            assert st.load_checkpoint() is None
        assert st.count() == 1  # the items are unaffected


# --------------------------------------------------------------------------- real crash
CHILD = textwrap.dedent("""
    import sys
    from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
    sig = MDPSignature(*map(int, sys.argv[2:6]), sys.argv[6])
    st = FeedbackStore(sys.argv[1], sig, synchronous=sys.argv[7])
    print("ready", flush=True)
    i = 0
    while True:
        seq = st.append("preference", '{"i": %d, "pad": "%s"}' % (i, "x" * 300), "id-%d" % i)
        print(seq, i, flush=True)
        i += 1
""")


def _read_lines(proc: subprocess.Popen, deadline: float, want: int | None) -> list[str]:
    """Read stdout lines until ``want`` lines (or EOF), failing at ``deadline``."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    buf = b""
    lines: list[str] = []
    try:
        while want is None or len(lines) < want:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(
                    f"timed out with {len(lines)} lines; stderr: {proc.stderr.read1(4096)!r}"
                )
            if not sel.select(timeout=min(remaining, 1.0)):
                continue
            chunk = os.read(proc.stdout.fileno(), 65536)
            if not chunk:
                break  # EOF
            buf += chunk
            *complete, buf = buf.split(b"\n")
            lines.extend(x.decode() for x in complete)
    finally:
        sel.close()
    return lines


@pytest.mark.parametrize("synchronous", ["FULL", "NORMAL"])
def test_kill_9_loses_no_acknowledged_item(tmp_path: Path, synchronous: str) -> None:
    path = tmp_path / "crash.sqlite3"
    n_ack = 150 if synchronous == "FULL" else 2000
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            CHILD,
            str(path),
            str(SIG.n_states),
            str(SIG.n_actions),
            str(SIG.n_features),
            str(SIG.horizon),
            SIG.digest,
            synchronous,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        deadline = time.monotonic() + 45
        lines = _read_lines(proc, deadline, n_ack + 1)
        os.kill(proc.pid, signal.SIGKILL)
        lines += _read_lines(
            proc, time.monotonic() + 10, None
        )  # acks already in the pipe count too
        proc.wait(timeout=10)
    finally:
        reap(proc)
    assert proc.returncode == -signal.SIGKILL
    assert lines[0] == "ready"
    acked = {}
    for line in lines[1:]:
        if line:
            seq, i = map(int, line.split())
            acked[seq] = i
    assert len(acked) >= n_ack

    with FeedbackStore(path, SIG) as st:
        stored = {it.seq: it for it in st.iter_items()}
        for seq, i in acked.items():
            assert seq in stored, f"acknowledged seq {seq} lost"
            assert stored[seq].item_id == f"id-{i}"
            assert json.loads(stored[seq].payload)["i"] == i
        assert st.count() >= len(acked)
        # the store keeps working after the crash
        assert st.append("preference", "{}", f"id-{max(acked.values())}") is None
        assert st.append("oracle", "{}") == max(stored) + 1


def test_a_live_process_holds_the_store_and_kill_9_leaves_no_stale_lock(tmp_path: Path) -> None:
    path = tmp_path / "held.sqlite3"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    args = [str(path), *map(str, (SIG.n_states, SIG.n_actions, SIG.n_features, SIG.horizon))]
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, *args, SIG.digest, "NORMAL"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        assert _read_lines(proc, time.monotonic() + 45, 2)[0] == "ready"
        with pytest.raises(StoreLockedError, match=f"pid {proc.pid}"):
            FeedbackStore(path, SIG)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        reap(proc)
    with FeedbackStore(path, SIG) as st:  # the kernel dropped the dead process's lock
        assert st.count() >= 1


def test_works_without_ros(tmp_path: Path) -> None:
    script = """
        import sys
        sys.modules["rclpy"] = None  # any import of rclpy now fails
        from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
        with FeedbackStore(sys.argv[1], MDPSignature(1, 1, 1, 1, "d")) as st:
            assert st.append("oracle", "{}") == 1
    """
    res = run_python(script, str(tmp_path / "s.sqlite3"))
    assert res.returncode == 0, res.stderr


# --------------------------------------------------------------------------- benchmark smoke test
@pytest.mark.slow
def test_benchmark_quick_runs() -> None:
    res = run_benchmark_quick("bench_store.py")
    assert "append (FULL" in res.stdout and "reload total" in res.stdout
