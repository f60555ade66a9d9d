"""Demonstration lapses through the product: the node's core (inline and in the worker process), the
``learn`` command on a bag, and the store, which keeps every item (a lapse is only a label)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from feedback_irl_ros.__main__ import main
from feedback_irl_ros.core import gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.sampling import uniform_policy
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner import LearnerConfig, LearnerCore, ProcessSolver
from feedback_irl_ros.sim.labeller import HiddenRewardLabeller

pytestmark = pytest.mark.timeout(120)

WALKS = {"station-w0", "station-w1"}


@pytest.fixture(scope="module")
def grid():
    return gridworld(8)


def _segment(traj) -> dict:
    return {"states": [int(s) for s in traj.states], "actions": [int(a) for a in traj.actions]}


@pytest.fixture(scope="module")
def messages(grid) -> dict[str, list[str]]:
    """6 clean demonstrations and 2 uniform walks from one station, and 100 clean preferences."""
    rng = np.random.default_rng(11)
    theta = rng.uniform(0.0, 100.0, grid.n_states)
    labeller = HiddenRewardLabeller(grid, theta)
    clean = labeller.segments(6, rng, policy=policy_for_reward(grid, theta))
    walks = labeller.segments(2, rng, policy=uniform_policy(grid))
    demos = [
        json.dumps({"trajectory": _segment(t), "id": f"station-{tag}{i}", "source": "station"})
        for tag, trajs in (("d", clean), ("w", walks))
        for i, t in enumerate(trajs)
    ]
    prefs = []
    segments = labeller.segments(200, rng, length=20)
    for i in range(100):
        a, b = labeller.preference(segments[2 * i], segments[2 * i + 1])
        prefs.append(
            json.dumps({"preferred": _segment(a), "rejected": _segment(b), "id": f"pref-{i}"})
        )
    return {"demonstration": demos, "preference": prefs}


def _solved(core: LearnerCore):
    for _ in range(20):
        out = core.solve_step()
        if out is not None and out.converged:
            return out
    raise AssertionError("no converged slice")


def _flagged(status: dict) -> set:
    return {c["id"] for c in status["last_solve"]["conflicts"] if c["kind"] == "demonstration"}


@pytest.mark.slow
def test_the_node_flags_walks_keeps_them_and_reports_the_station(grid, messages, tmp_path):
    config = LearnerConfig(solve_time_budget=20.0)
    path, signature = tmp_path / "store.sqlite3", MDPSignature.from_mdp(grid)
    process = ProcessSolver(grid)
    stored = LearnerCore(grid, config, store=FeedbackStore(path, signature))
    stored.reload()
    try:
        cores = (stored, LearnerCore(grid, config, solver=process))
        for core in cores:
            for kind, texts in messages.items():
                core.ingest(kind, [(t, time.time_ns()) for t in texts])
        for core in cores:
            _solved(core)
            status = core.status()
            # the worker's replica holds the demonstrations' sources too
            assert _flagged(status) == WALKS
            conflicts = [
                c for c in status["last_solve"]["conflicts"] if c["kind"] == "demonstration"
            ]
            assert all(
                c["error_probability"] > 0.5 and 0 < c["probability"] < 1 for c in conflicts
            )
            level, _, values = core.health()
            assert level == "OK"
            assert 0.0 < values["noise.demonstration[station].error_rate"] < 1.0
            assert values["noise.demonstration[station].rationality"] == 1.0
            assert status["accepted"] == 108  # a lapse stays an item
    finally:
        process.close()
        stored.close()
    # reloaded from the store: every item, the same flags
    again = LearnerCore(grid, config, store=FeedbackStore(path, signature))
    assert again.reload().items == 108
    _solved(again)
    assert _flagged(again.status()) == WALKS
    again.close()


def test_learn_on_a_bag_flags_the_walks(grid, messages, tmp_path: Path, capsys):
    pytest.importorskip("rosbags.typesys")
    from feedback_irl_ros.io.bag import BagWriter, TopicInfo, serialize_string

    bag = tmp_path / "bag"
    topics = {
        kind: TopicInfo(f"/feedback/{kind}", "std_msgs/msg/String", "reliable_volatile")
        for kind in messages
    }
    with BagWriter(bag) as w:
        for info in topics.values():
            w.add_topic(info)
        t = 1_700_000_000_000_000_000
        for kind, texts in messages.items():
            for text in texts:
                t += 1_000_000
                w.write(topics[kind].name, t, serialize_string(text))
    out = tmp_path / "result.npz"
    assert main(["learn", "gridworld:8", str(bag), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert (
        "noise: demonstration 'station' (8 items): rationality 1 (reference), lapse rate" in text
    )
    with np.load(out) as r:
        flagged = {
            str(i)
            for i, kind in zip(r["conflict_ids"], r["conflict_kinds"])
            if str(kind) == "demonstration"
        }
        assert flagged == WALKS
        noise = json.loads(str(r["noise"]))
        assert ("demonstration", "station") in {(n["kind"], n["source"]) for n in noise}
