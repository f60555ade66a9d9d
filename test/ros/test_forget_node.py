"""Forgetting through the learner node: each selector on ``feedback/forget``, the recorded bag, a restart,
``learn`` and ``export`` on what it leaves (the node built in a private rclpy context, callbacks by hand)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from feedback_irl_ros.__main__ import main as cli
from feedback_irl_ros.core import FeedbackSet, SolverSettings, gridworld
from feedback_irl_ros.core.solvers import solve
from feedback_irl_ros.io.bag import serialize_string
from feedback_irl_ros.io.feedback_files import read_feedback_jsonl
from feedback_irl_ros.io.messages import parse_message
from feedback_irl_ros.nodes.learner_node import LearnerNode
from feedback_irl_ros.offline import learn, load_feedback
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(120)
S = 1_000_000_000
T0 = 1_700_000_000
MDP = gridworld(4)
SETTINGS = SolverSettings(model="constraints", multiplier_cap=10.0)


class _Recorder:
    def __init__(self) -> None:
        self.messages: list = []

    def publish(self, msg: Any) -> None:
        self.messages.append(msg)


def _node(ctx, store: Path, bag: Path | None = None) -> LearnerNode:
    from rclpy.parameter import Parameter

    params = dict(
        store_path=str(store),
        record_path=str(bag) if bag else "none",
        mdp="gridworld:4",
        solver_process=False,
        model="constraints",
        multiplier_cap=10.0,
        solve_time_budget=30.0,
    )
    node = LearnerNode(
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
        namespace="/unit",
    )
    node._pub = {k: _Recorder() for k in node._pub}
    return node


@pytest.fixture(scope="module")
def messages() -> list[tuple[str, str]]:
    theta = true_reward(MDP, 3)
    good = FeedbackGenerator(MDP, theta, np.random.default_rng(102), source="good")
    bad = FeedbackGenerator(MDP, -theta, np.random.default_rng(103), source="bad")
    out = [("demonstration", t) for t in good.make("demonstration", 3)]
    for kind, n in (("preference", 24), ("star_rating", 9), ("oracle", 3)):
        out += [(kind, t) for t in good.make(kind, n)] + [
            (kind, t) for t in bad.make(kind, n // 3)
        ]
    return out


REQUESTS = {
    "ids": lambda msgs: {
        "ids": [json.loads(t)["id"] for _, t in msgs[4:30:4]],
        "reason": "mis-clicks",
    },
    "source": lambda msgs: {
        "source": "bad",
        "reason": "station miscalibrated",
        "requested_by": "op",
    },
    "time": lambda msgs: {"since": T0 + 10, "until": T0 + 30},
    "combined": lambda msgs: {"source": "bad", "since": T0 + 20, "id": "req-1"},
}


def _rest(msgs, request: dict) -> list[tuple[str, str]]:
    out = []
    for i, (kind, text) in enumerate(msgs):
        body = json.loads(text)
        hit = (
            ("ids" not in request or body["id"] in request["ids"])
            and ("source" not in request or body["source"] == request["source"])
            and ("since" not in request or T0 + i >= request["since"])
            and ("until" not in request or T0 + i < request["until"])
        )
        if not hit:
            out.append((kind, text))
    return out


def _solved(node: LearnerNode) -> np.ndarray:
    from std_srvs.srv import Trigger

    for _ in range(50):
        response = node._on_solve_now(Trigger.Request(), Trigger.Response())
        if "converged" in response.message:
            break
    assert response.success and "converged" in response.message, response.message
    return np.asarray(node._pub["reward_weights"].messages[-1].data)


def _offline(msgs) -> np.ndarray:
    fs = FeedbackSet(MDP.n_features)
    for kind, text in msgs:
        fs.add(parse_message(kind, text, MDP).item)
    result = solve(MDP, fs, SETTINGS)
    assert result.success
    return result.theta


def _close(node: LearnerNode) -> None:
    node.close()
    node.destroy_node()


@pytest.mark.parametrize("selector", list(REQUESTS))
def test_forget_on_the_topic_then_restart_bag_learn_and_export(
    rcl_context, tmp_path: Path, messages, selector: str
) -> None:
    store, bag = tmp_path / "store.sqlite3", tmp_path / "bag"
    request = REQUESTS[selector](messages)
    rest = _rest(messages, request)
    assert 0 < len(rest) < len(messages)
    node = _node(rcl_context, store, bag)
    try:
        for i, (kind, text) in enumerate(messages):
            node._feedback_callback(kind)(
                serialize_string(text), {"received_timestamp": (T0 + i) * S}
            )
        before = _solved(node)
        node._on_forget(
            serialize_string(json.dumps(request)), {"received_timestamp": (T0 + 100) * S}
        )
        node._on_forget(serialize_string('{"reason": "no selection"}'), {})
        results = [json.loads(m.data) for m in node._pub["feedback/forget/result"].messages]
        assert results[0]["forgotten"] == len(messages) - len(rest) and results[0]["error"] is None
        assert results[0]["request"] == request
        assert results[1]["forgotten"] == 0 and "at least one of" in results[1]["error"]
        status = json.loads(node._pub["learner_status"].messages[-1].data)
        assert status["accepted"] == len(rest)
        assert sum(status["forgotten"]["counts"].values()) == len(messages) - len(rest)
        assert status["forgotten"]["last"]["forgotten"] == len(messages) - len(rest)
        after = _solved(node)
        tol = 2e-3 * max(1.0, float(np.abs(after).max()))
        np.testing.assert_allclose(after, _offline(rest), rtol=0, atol=tol)
        assert np.abs(after - before).max() > 10 * tol
        # a forgotten message sent again is a duplicate
        dropped = next(m for m in messages if m not in rest)
        node._feedback_callback(dropped[0])(serialize_string(dropped[1]), {})
        assert json.loads(node._pub["learner_status"].messages[-1].data)["accepted"] == len(rest)
    finally:
        _close(node)
    # a restart does not bring them back
    node = _node(rcl_context, store)
    try:
        assert node.core.n_items == len(rest)
        np.testing.assert_allclose(_solved(node), after, rtol=0, atol=tol)
    finally:
        _close(node)
    # learn on the recorded bag applies the recorded request where it came
    loaded = load_feedback(bag, MDP)
    assert len(loaded.items) == len(rest) and loaded.forget_requests == 1
    assert [m.item_id for m in loaded.items] == [json.loads(t)["id"] for _, t in rest]
    np.testing.assert_allclose(learn(MDP, loaded.items, SETTINGS).theta, after, rtol=0, atol=tol)
    # learn on the store, and on its export, honour the tombstones too
    assert (
        cli(
            [
                "learn",
                "gridworld:4",
                str(store),
                "--out",
                str(tmp_path / "r.npz"),
                "--model",
                "constraints",
                "--multiplier-cap",
                "10",
            ]
        )
        == 0
    )
    np.testing.assert_allclose(np.load(tmp_path / "r.npz")["theta"], after, rtol=0, atol=tol)
    for source in (store, bag):
        out = tmp_path / f"{source.name}.jsonl"
        args = ["export", str(source), "--out", str(out)] + (
            [] if source == store else ["--mdp", "gridworld:4"]
        )
        assert cli(args) == 0
        lines = [json.loads(x) for x in out.read_text().splitlines()]
        assert [ln["message"]["id"] for ln in lines] == [json.loads(t)["id"] for _, t in rest]
        assert all(ln["message"]["source"] and ln["message"]["stamp"] for ln in lines)
        received = [ln["received"] for ln in lines]
        assert received == sorted(received) and received[0] >= T0
        parsed = list(read_feedback_jsonl(out, MDP))
        np.testing.assert_allclose(learn(MDP, parsed, SETTINGS).theta, after, rtol=0, atol=tol)


def test_replay_rewrites_a_time_range_into_the_ids_it_selected() -> None:
    from feedback_irl_ros.nodes.replay import Played, feedback_topics, replayed_forget

    assert feedback_topics(["/r/feedback/forget", "/r/feedback/oracle", "/r/reward_weights"]) == [
        "/r/feedback/forget",
        "/r/feedback/oracle",
    ]
    played = Played()
    for i, (item_id, source) in enumerate([("a", "s"), ("b", "t"), ("c", "s"), (None, "t")]):
        body = {"source": source} if item_id is None else {"id": item_id, "source": source}
        played.add(json.dumps(body), (T0 + i) * S)
    played.add("not json", (T0 + 4) * S)
    text, warning = replayed_forget(
        json.dumps({"since": T0 + 0.5, "until": T0 + 2.5, "id": "q", "reason": "r"}),
        played,
        10 * S,
    )
    assert json.loads(text) == {"ids": ["b", "c"], "id": "q", "reason": "r"} and warning is None
    text, _ = replayed_forget(json.dumps({"source": "s", "until": T0 + 3}), played, 10 * S)
    assert json.loads(text) == {"ids": ["a", "c"]}
    # an item without an id: the range is shifted onto the replay's clock instead, with a warning
    text, warning = replayed_forget(json.dumps({"source": "t", "since": T0 + 2}), played, 10 * S)
    assert json.loads(text) == {"source": "t", "since": T0 + 12} and "no id" in warning
    for unchanged in ('{"source": "s"}', '{"bad": 1}'):
        assert replayed_forget(unchanged, played, 10 * S) == (unchanged, None)
