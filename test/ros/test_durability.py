"""Durability and recording of the learner node: crash, restart, refused stores, rosbag2 recording.

Real processes over real DDS (see ``conftest.py``); the crash is a real
``kill -9`` of the learner in the middle of a burst.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import NodeProcess, learner_args, start_sender

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.io.bag import BagReader, deserialize_string
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(150)

KINDS = ("demonstration", "preference", "star_rating", "oracle")
TOPIC = {k: f"feedback/{k}" for k in KINDS}


def messages(
    n_side: int, per_kind: int, seed: int, source: str = "station"
) -> list[tuple[str, str]]:
    mdp = gridworld(n_side)
    gen = FeedbackGenerator(
        mdp, true_reward(mdp, seed), np.random.default_rng(seed), source=source
    )
    per = {k: gen.make(k, per_kind) for k in KINDS}
    return [(TOPIC[k], per[k][i]) for i in range(per_kind) for k in KINDS]


def store_counts(path: Path, n_side: int) -> tuple[dict[str, int], set[str]]:
    with FeedbackStore(path, MDPSignature.from_mdp(gridworld(n_side)), verify=True) as store:
        return store.counts_by_kind(), {item.item_id for item in store.iter_items()}


@pytest.mark.slow
def test_kill_9_mid_burst_loses_no_acknowledged_item(start_learner, tmp_path):
    store = tmp_path / "store" / "feedback.sqlite3"
    first = start_learner("_a", mdp="gridworld:6", store_path=store, solve_period=0.3)
    burst = messages(6, 400, seed=11)  # 1600 messages with unique ids
    sent_ids = {json.loads(text)["id"] for _, text in burst}
    sender = start_sender(tmp_path, "crash_burst", first.ns, burst)
    # kill as soon as the learner has acknowledged part of the burst
    first.wait_status(lambda s: s["accepted"] >= 300, 90, "part of the burst acknowledged")
    acknowledged = max(json.loads(m.data)["accepted"] for m in list(first.status.messages))
    first.proc.kill9()
    assert first.proc.returncode == -9
    # the sender waits for the acks of a dead reader, deaf to SIGINT and SIGTERM: kill it at once
    sender.stop(sigint_timeout=0.0, sigterm_timeout=0.0)

    counts, ids = store_counts(store, 6)
    stored = sum(counts.values())
    print(f"kill -9 after {acknowledged} acknowledged; {stored} in the store")
    assert stored >= acknowledged > 0  # every acknowledged item survived the crash
    assert ids <= sent_ids and len(ids) == stored

    second = start_learner("_b", mdp="gridworld:6", store_path=store, solve_period=0.3)
    st = second.wait_status(lambda s: s["store"]["reloaded"] == stored, 60, "the reloaded store")
    assert st["counts"] == {k: counts.get(k, 0) for k in KINDS}
    assert st["accepted"] == stored and st["store"]["reload_skipped"] == 0
    # re-sending the whole burst adds exactly what was missing: nothing lost, nothing doubled
    resend = start_sender(tmp_path, "crash_resend", second.ns, burst)
    st = second.wait_status(
        lambda s: s["accepted"] == 1600, 90, "the whole burst after the re-send"
    )
    assert st["duplicates"] == stored and st["counts"] == {k: 400 for k in KINDS}
    assert resend.wait(60) == 0
    # the store serves one learner at a time: read it after the stop
    assert second.proc.stop()[0] == 0
    counts_after, ids_after = store_counts(store, 6)
    assert counts_after == {k: 400 for k in KINDS} and ids_after == sent_ids


@pytest.mark.slow
def test_restart_reloads_and_first_solve_is_warm(start_learner, tmp_path):
    store = tmp_path / "feedback.sqlite3"
    first = start_learner("_a", mdp="gridworld:5", store_path=store, solve_period=0.2)
    start_sender(tmp_path, "warm_a", first.ns, messages(5, 10, seed=12))
    st = first.wait_status(
        lambda s: (
            (s["last_solve"] or {}).get("status") == "CONVERGED"
            and s["last_solve"]["feedback_items"] == 40
        ),
        60,
        "a converged solve on 40 items",
    )
    # the weights travel on their own topic and may arrive after the status (or, if the subscription
    # matched late, only as the transient-local latest): wait for them, and read the last one after
    # the graceful stop, by which time every reliable sample the learner sent has been delivered
    first.weights.wait_for(lambda m: m, 20, "weights from the first learner")
    assert first.proc.stop() == (0, "sigint")
    weights_before = first.weights.latest()

    second = start_learner("_b", mdp="gridworld:5", store_path=store, solve_period=3600.0)
    st = second.wait_status(lambda s: s["store"]["reloaded"] == 40, 40, "the reload")
    assert st["store"]["checkpoint"] == "loaded" and st["accepted"] == 40
    # the checkpoint's outputs are published at once, before any solve
    weights = second.weights.wait_for(lambda m: m, 20, "weights from the checkpoint")[-1]
    assert second.latest_status()["solver"]["solves"] == 0
    np.testing.assert_allclose(np.asarray(weights.data), np.asarray(weights_before.data))
    from std_srvs.srv import Trigger

    reply = second.client.call(Trigger, f"{second.name}/solve_now", Trigger.Request(), 60)
    assert reply.success and "checkpoint start" in reply.message, reply.message
    st = second.wait_status(lambda s: s["solver"]["solves"] >= 1, 20, "the first solve")
    assert st["last_solve"]["warm"] is True and st["last_solve"]["warm_source"] == "checkpoint"


def _start_expecting_failure(tmp_path: Path, store: Path, mdp: str) -> tuple[int, str]:
    proc = NodeProcess(
        learner_args("/t_refused", mdp=mdp, store_path=store), tmp_path / "refused.log"
    )
    code = proc.wait(40)
    output = proc.output()
    proc.stop()
    assert code is not None, f"the learner did not exit: {output}"
    return code, output


def test_a_store_from_another_mdp_is_refused(tmp_path):
    store = tmp_path / "feedback.sqlite3"
    FeedbackStore(store, MDPSignature.from_mdp(gridworld(4))).close()
    code, output = _start_expecting_failure(tmp_path, store, "gridworld:5")
    assert code == 2
    assert "refusing the feedback store" in output and "different MDP" in output
    assert "n_states: stored 16, current 25" in output


@pytest.mark.parametrize("damage", ["garbage", "not_a_store", "truncated"])
def test_a_corrupt_store_is_detected_and_reported(tmp_path, damage):
    store = tmp_path / "feedback.sqlite3"
    if damage == "garbage":
        store.write_bytes(os.urandom(8192))
    elif damage == "not_a_store":
        with sqlite3.connect(store) as conn:
            conn.execute("CREATE TABLE something_else (x INTEGER)")
    else:
        with FeedbackStore(store, MDPSignature.from_mdp(gridworld(4))) as st:
            st.append_many(
                [
                    (
                        "oracle",
                        json.dumps({"reward": i, "segment": {"feature_counts": [0.0] * 16}}),
                        f"o{i}",
                    )
                    for i in range(3000)
                ]
            )
        size = store.stat().st_size
        with open(store, "r+b") as fh:
            fh.truncate(size // 2)
    code, output = _start_expecting_failure(tmp_path, store, "gridworld:4")
    assert code == 2
    assert "corrupt feedback store" in output, output


@pytest.mark.slow
def test_recording_under_a_2000_message_burst_misses_nothing(start_learner, tmp_path):
    bag = tmp_path / "bag"
    learner = start_learner(mdp="gridworld:6", record_path=bag, solve_period=0.5)
    a = messages(6, 250, seed=13, source="rec_a")
    b = messages(6, 250, seed=14, source="rec_b")
    invalid = [
        (TOPIC[KINDS[i % 4]], json.dumps({"id": f"junk-{i}", "nonsense": i})) for i in range(40)
    ]
    s1 = start_sender(tmp_path, "rec_a", learner.ns, a + invalid[:20])
    s2 = start_sender(tmp_path, "rec_b", learner.ns, b + invalid[20:])
    assert s1.wait(90) == 0 and s2.wait(90) == 0
    st = learner.wait_status(
        lambda s: (
            s["accepted"] == 2000
            and s["rejected"] == 40
            and s["published"]["feedback_items"] == 2000
        ),
        90,
        "the burst learned from",
    )
    learner.rejected.wait_for(lambda m: len(m) == 40, 20, "40 rejection reports")
    time.sleep(1.5)  # at least one more diagnostics message
    assert learner.proc.stop() == (0, "sigint")
    assert st["recording"]["path"] == str(bag)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a cleanly closed bag reads without any warning
        reader = BagReader(bag)
    assert reader.complete
    ns = learner.ns
    counts = reader.message_counts
    sent = {t: [text for topic, text in a + b + invalid if topic == t] for t in TOPIC.values()}
    for topic, texts in sent.items():
        assert counts[f"{ns}/{topic}"] == len(texts)
        recorded = [deserialize_string(cdr) for _, _, cdr in reader.messages([f"{ns}/{topic}"])]
        assert sorted(recorded) == sorted(
            texts
        )  # every input, byte for byte, rejected ones included
    assert counts[f"{ns}/feedback/rejected"] == 40
    for out in ("reward_weights", "policy", "learner_status"):
        assert counts[f"{ns}/{out}"] >= 1
    assert counts["/diagnostics"] >= 1
    assert reader.topics[f"{ns}/policy"].qos == "latched"
    assert reader.topics[f"{ns}/feedback/preference"].qos == "reliable_volatile"
    assert reader.topics["/diagnostics"].msgtype == "diagnostic_msgs/msg/DiagnosticArray"
    last_status = [deserialize_string(c) for _, _, c in reader.messages([f"{ns}/learner_status"])][
        -1
    ]
    assert json.loads(last_status)["accepted"] == 2000
