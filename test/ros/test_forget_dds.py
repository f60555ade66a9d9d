"""Forgetting over DDS: a live learner forgets, a restart keeps it forgotten, and its recorded bag
replayed into a fresh learner (and learned offline) reaches the same end state."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import NodeProcess, start_sender

from feedback_irl_ros.core import SolverSettings, gridworld
from feedback_irl_ros.offline import learn, load_feedback
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

MDP = gridworld(4)
#: The three learners and `learn` meet within the tolerance below only if each solves tightly: ADMM's
#: residual tolerance at the node's 1e-4 left two of them 2.2e-3 of max |theta| apart.
EPS = 1e-6
PARAMS = dict(
    mdp="gridworld:4",
    model="constraints",
    multiplier_cap=10.0,
    solve_period=0.2,
    solve_time_budget=2.0,
    eps_abs=EPS,
    eps_rel=EPS,
)


def _batch(seed: int, source: str, sign: float) -> list[tuple[str, str]]:
    gen = FeedbackGenerator(
        MDP, sign * true_reward(MDP, 3), np.random.default_rng(seed), source=source
    )
    out = [("feedback/demonstration", t) for t in gen.make("demonstration", 2)] if sign > 0 else []
    for kind, n in (("preference", 15), ("star_rating", 6), ("oracle", 2)):
        out += [(f"feedback/{kind}", t) for t in gen.make(kind, n)]
    return out


@pytest.mark.slow
def test_forget_live_restart_and_replay_of_the_recording(
    start_learner, ros_client, tmp_path: Path
) -> None:
    from std_msgs.msg import String

    from feedback_irl_ros.nodes.ros_conversions import EVENT_QOS, FEEDBACK_QOS

    store, bag = tmp_path / "a.sqlite3", tmp_path / "bag"
    first = start_learner(store_path=store, record_path=bag, **PARAMS)
    results = ros_client.subscribe(String, f"{first.ns}/feedback/forget/result", EVENT_QOS)
    one = _batch(100, "good", 1.0) + _batch(101, "bad", -1.0)
    two = _batch(102, "good", 1.0) + _batch(103, "bad", -1.0)
    assert start_sender(tmp_path, "one", first.ns, one).wait(60) == 0
    first.wait_status(lambda st: st["accepted"] == len(one), 60, "the first batch")
    between = time.time()
    time.sleep(0.05)
    assert start_sender(tmp_path, "two", first.ns, two).wait(60) == 0
    first.wait_status(lambda st: st["accepted"] == len(one) + len(two), 60, "the second batch")
    # forget what the bad station sent before `between` (a time range and a source)
    forget = ros_client.publisher(String, f"{first.ns}/feedback/forget", FEEDBACK_QOS)
    ros_client.wait_for_subscribers(forget)
    request = {"source": "bad", "until": between, "reason": "station miscalibrated", "id": "f-1"}
    forget.publish(String(data=json.dumps(request)))
    n_bad = sum(1 for _, t in one if json.loads(t)["source"] == "bad")
    result = json.loads(
        results.wait_for(lambda msgs: msgs[-1] if msgs else None, 30, "the result").data
    )
    assert result["forgotten"] == n_bad and result["error"] is None
    n_rest = len(one) + len(two) - n_bad
    status, weights = first.converged_weights(n_rest)
    assert sum(status["forgotten"]["counts"].values()) == n_bad
    assert first.proc.stop()[0] == 0
    tol = 2e-3 * max(1.0, float(np.abs(weights).max()))

    # a restart on the same store: still forgotten
    again = start_learner(store_path=store, **PARAMS)
    _, restarted = again.converged_weights(n_rest)
    np.testing.assert_allclose(restarted, weights, rtol=0, atol=tol)
    assert again.proc.stop()[0] == 0

    # the recording replayed into a fresh learner: the same end state
    fresh = start_learner(store_path=tmp_path / "b.sqlite3", **PARAMS)
    replay = NodeProcess(
        ["-m", "feedback_irl_ros", "replay", str(bag), "--rate", "0"], tmp_path / "replay.log"
    )
    assert replay.wait(90) == 0, replay.output()[-3000:]
    status, replayed = fresh.converged_weights(n_rest)
    assert sum(status["forgotten"]["counts"].values()) == n_bad
    np.testing.assert_allclose(replayed, weights, rtol=0, atol=tol)
    # and learned offline from the bag
    loaded = load_feedback(bag, MDP)
    assert len(loaded.items) == n_rest and sum(loaded.forgotten.values()) == n_bad
    offline = learn(
        MDP,
        loaded.items,
        SolverSettings(model="constraints", multiplier_cap=10.0, eps_abs=EPS, eps_rel=EPS),
    )
    np.testing.assert_allclose(offline.theta, weights, rtol=0, atol=tol)
