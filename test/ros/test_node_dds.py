"""Integration tests of the learner node over real DDS, in separate processes.

Every learner runs as its own process in this session's private ROS domain
(localhost discovery, see ``conftest.py``) under a namespace of its own;
feedback comes from sender processes (other "operator stations") or from the
test's own participant.  Assertions are on counts and ordering reported by the
node, never on wall-clock speed; every wait has a deadline.
"""

from __future__ import annotations

import base64
import json
import signal
import time

import numpy as np
import pytest
from conftest import NodeProcess, RosClient, node_args, ros_env, start_sender

from feedback_irl_ros.core import SolverSettings, gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.nodes.ros_conversions import FEEDBACK_QOS, multiarray_to_array
from feedback_irl_ros.offline import learn, load_feedback
from feedback_irl_ros.sim.evaluation import PolicyEvaluator
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(120)

KINDS = ("demonstration", "preference", "star_rating", "oracle")
TOPIC = {k: f"feedback/{k}" for k in KINDS}
#: Tolerances no solver reaches: every slice runs for its whole time budget.
NEVER_CONVERGES = {"eps_abs": 0.0, "eps_rel": 1e-300}


def messages(
    spec: str, per_kind: int, seed: int = 0, source: str = "station"
) -> list[tuple[str, str]]:
    """Valid messages of all four kinds, interleaved, as (relative topic, JSON)."""
    n = int(spec.split(":")[1])
    mdp = gridworld(n)
    gen = FeedbackGenerator(
        mdp, true_reward(mdp, seed), np.random.default_rng(seed), source=source
    )
    per = {k: gen.make(k, per_kind) for k in KINDS}
    return [(TOPIC[k], per[k][i]) for i in range(per_kind) for k in KINDS]


def dims(msg) -> list[tuple[str, int, int]]:
    return [(d.label, d.size, d.stride) for d in msg.layout.dim]


@pytest.mark.slow
def test_feedback_of_all_kinds_gives_weights_and_policy(start_learner, tmp_path):
    learner = start_learner(solve_period=0.3)
    items = messages("gridworld:8", 10)
    sender = start_sender(tmp_path, "station_a", learner.ns, items)
    st = learner.wait_status(
        lambda s: s["accepted"] == 40 and s["published"]["feedback_items"] == 40,
        60,
        "40 accepted items folded into published outputs",
    )
    assert st["counts"] == {k: 10 for k in KINDS} and st["rejected"] == 0 and st["duplicates"] == 0
    assert st["mdp"]["n_states"] == 64 and st["mdp"]["horizon"] == 20
    weights = learner.weights.wait_for(lambda m: m, 10, "reward_weights")[-1]
    policy = learner.policy.wait_for(lambda m: m, 10, "policy")[-1]
    assert dims(weights) == [("feature", 64, 64)] and len(weights.data) == 64
    assert (
        dims(policy) == [("t", 20, 6400), ("s", 64, 320), ("a", 5, 5)]
        and policy.layout.data_offset == 0
    )
    pi, _ = multiarray_to_array(policy)
    np.testing.assert_allclose(pi.sum(axis=2), 1.0, atol=1e-9)
    assert np.all(np.isfinite(multiarray_to_array(weights)[0]))
    assert sender.wait(60) == 0, sender.output()


@pytest.mark.slow
def test_late_subscriber_gets_the_latched_outputs(start_learner, tmp_path, ros_client: RosClient):
    from std_msgs.msg import Float64MultiArray, String

    from feedback_irl_ros.nodes.ros_conversions import LATCHED_QOS

    learner = start_learner(solve_period=0.2)
    start_sender(tmp_path, "station_b", learner.ns, messages("gridworld:8", 3))
    learner.wait_status(lambda s: s["published"]["feedback_items"] == 12, 60, "published outputs")
    time.sleep(1.0)  # nothing new is published from here on (no new feedback)
    early = (learner.weights, learner.policy, learner.status)
    published = [len(c.messages) for c in early]
    late_w = ros_client.subscribe(Float64MultiArray, f"{learner.ns}/reward_weights", LATCHED_QOS)
    late_p = ros_client.subscribe(Float64MultiArray, f"{learner.ns}/policy", LATCHED_QOS)
    late_s = ros_client.subscribe(String, f"{learner.ns}/learner_status", LATCHED_QOS)
    late_w.wait_for(lambda m: m, 10, "latched reward_weights")
    late_p.wait_for(lambda m: m, 10, "latched policy")
    late_s.wait_for(lambda m: m, 10, "latched learner_status")
    # nothing was published after the late subscriptions: what they got is the durable copy of the last
    assert [len(c.messages) for c in early] == published
    assert late_w.latest().data == learner.weights.latest().data
    assert late_s.latest().data == learner.status.latest().data
    assert dims(late_p.latest()) == [("t", 20, 6400), ("s", 64, 320), ("a", 5, 5)]
    assert json.loads(late_s.latest().data)["accepted"] == 12


INVALID = [
    ("preference", "{not json", "(root)", "invalid JSON"),
    (
        "preference",
        json.dumps({"id": "bad-pref", "preferred": {"states": [0]}, "rejected": {"states": [1]}}),
        "rejected.actions",
        "missing",
    ),
    (
        "preference",
        json.dumps(
            {
                "preferred": {"states": [64], "actions": [0]},
                "rejected": {"states": [0], "actions": [0]},
            }
        ),
        "preferred.states[0]",
        "out of range",
    ),
    (
        "demonstration",
        json.dumps({"trajectory": {"states": [0, 1, 2], "actions": [0, 0, 0]}}),
        "trajectory.states",
        "full horizon",
    ),
    (
        "star_rating",
        json.dumps({"segment": {"states": [0], "actions": [0]}, "stars": 0}),
        "stars",
        ">= 1",
    ),
    (
        "star_rating",
        json.dumps({"segment": {"states": [0], "actions": [0]}, "stars": 42}),
        "stars",
        "max_stars",
    ),
    (
        "oracle",
        '{"segment": {"states": [0], "actions": [0]}, "reward": Infinity}',
        "(root)",
        "non-finite",
    ),
    (
        "oracle",
        json.dumps({"segment": {"states": [0], "actions": [0]}, "reward": "high"}),
        "reward",
        "number",
    ),
    (
        "oracle",
        json.dumps({"segment": {"states": [0], "actions": [9]}, "reward": 1.0}),
        "segment.actions[0]",
        "out of range",
    ),
    (
        "demonstration",
        json.dumps({"trajectory": {"feature_counts": [1.0] * 63}}),
        "trajectory.feature_counts",
        "expected 64",
    ),
    (
        "demonstration",
        json.dumps({"trajectory": {"states": [0] * 20, "actions": [0] * 20}, "colour": "red"}),
        "colour",
        "unexpected",
    ),
    ("preference", "x" * 1_000_001, "(root)", "max_message_bytes"),
]


@pytest.mark.slow
def test_invalid_messages_are_rejected_while_valid_ones_flow(start_learner, tmp_path):
    learner = start_learner(solve_period=0.3)
    valid = messages("gridworld:8", 6, seed=1)
    items: list[tuple[str, str]] = []
    for i, (kind, text, _, _) in enumerate(INVALID):
        items += valid[2 * i : 2 * i + 2]
        items.append((TOPIC[kind], text))
    items += valid[2 * len(INVALID) :]
    start_sender(tmp_path, "station_c", learner.ns, items)
    st = learner.wait_status(
        lambda s: s["accepted"] == len(valid) and s["rejected"] == len(INVALID),
        60,
        "every valid message accepted and every invalid one rejected",
    )
    assert st["published"]["feedback_items"] <= len(valid)
    learner.rejected.wait_for(lambda m: len(m) >= len(INVALID), 20, "feedback/rejected reports")
    reports = learner.rejections()
    assert len(reports) == len(INVALID)
    for kind in KINDS:  # DDS keeps the order per topic (not across topics)
        expected = [case for case in INVALID if case[0] == kind]
        got = [r for r in reports if r["topic"] == f"{learner.ns}/{TOPIC[kind]}"]
        assert len(got) == len(expected), (kind, got)
        for case, report in zip(expected, got):
            _check_rejection(case, report)
    assert next(r for r in reports if r["field"] == "rejected.actions")["id"] == "bad-pref"
    learner.wait_status(
        lambda s: s["published"]["feedback_items"] == len(valid), 30, "solve after the rejections"
    )
    assert learner.proc.returncode is None  # still running


def _check_rejection(case: tuple, report: dict) -> None:
    kind, text, field, reason = case
    assert report["kind"] == kind
    assert report["field"] == field, report
    assert reason.lower() in report["reason"].lower(), report
    assert len(report["input"]) <= 256 and report["input_chars"] == len(text)


@pytest.mark.slow
def test_burst_of_2000_from_two_publishers_loses_nothing(start_learner, tmp_path):
    learner = start_learner(solve_period=0.5, solve_time_budget=0.5)
    a = messages("gridworld:8", 250, seed=2, source="station_a")
    b = messages("gridworld:8", 250, seed=3, source="station_b")
    assert len(a) == len(b) == 1000
    replay = a[:100]  # station b re-sends 100 of station a's messages: idempotent by id
    s1 = start_sender(tmp_path, "burst_a", learner.ns, a)
    s2 = start_sender(tmp_path, "burst_b", learner.ns, b + replay)
    assert s1.wait(90) == 0, s1.output()
    assert s2.wait(90) == 0, s2.output()
    st = learner.wait_status(
        lambda s: s["accepted"] + s["duplicates"] == 2100, 60, "2100 messages processed"
    )
    assert st["accepted"] == 2000 and st["duplicates"] == 100 and st["rejected"] == 0
    assert st["counts"] == {k: 500 for k in KINDS}
    assert st["ingest"]["largest_batch"] > 1  # bursts are drained in batches


def _signed_messages(keys_dir, per_kind: int) -> tuple[list[tuple[str, str]], list[tuple]]:
    """Signed station_a feedback and the forgeries, as (topic, JSON) and (kind, JSON, field, reason)."""
    from feedback_irl_ros.io.signing import StationKey, signing_input

    key_a = StationKey.load(keys_dir / "station_a.key")
    key_b = StationKey.load(keys_dir / "station_b.key")
    mdp = gridworld(8)
    gen = FeedbackGenerator(
        mdp, true_reward(mdp, 4), np.random.default_rng(4), source="station_a", key=key_a
    )
    per = {k: gen.make(k, per_kind) for k in KINDS}
    valid = [(TOPIC[k], per[k][i]) for i in range(per_kind) for k in KINDS]
    rating = {"segment": {"states": [1, 2, 3], "actions": [0, 1, 2]}, "stars": 3, "stamp": 1.0}
    tampered = json.loads(per["star_rating"][0])
    tampered.update(stars=1 + tampered["stars"] % 10, id="forged-1")
    # station b's key over a message that says station_a
    other = {**rating, "id": "forged-2", "source": "station_a"}
    other["signature"] = base64.b64encode(
        key_b.private_key.sign(signing_input("star_rating", other))
    ).decode()
    forgeries = [
        (
            "star_rating",
            json.dumps({**rating, "id": "forged-0", "source": "station_a"}),
            "signature",
            "source 'station_a' is in the keyring, so its messages must be signed",
        ),
        ("star_rating", json.dumps(tampered), "signature", "changed after it was signed"),
        (
            "star_rating",
            json.dumps(other),
            "signature",
            "signed with the key of source 'station_b'",
        ),
        (
            "star_rating",
            json.dumps({**rating, "id": "forged-3", "source": "nobody"}),
            "signature",
            "missing, and require_signed is on",
        ),
    ]
    return valid, forgeries


@pytest.mark.slow
def test_require_signed_accepts_signed_feedback_and_rejects_forgeries(start_learner, tmp_path):
    from feedback_irl_ros.io.signing import keygen

    for station in ("station_a", "station_b"):
        _, keyring = keygen(station, tmp_path / "keys")
    learner = start_learner(
        solve_period=0.3,
        keyring=str(keyring),
        require_signed=True,
        store_path=str(tmp_path / "store.sqlite3"),
    )
    valid, forgeries = _signed_messages(tmp_path / "keys", 6)
    items = list(valid)
    for i, (kind, text, _, _) in enumerate(forgeries):
        items.insert(3 * i + 1, (TOPIC[kind], text))
    items.append(valid[0])  # a replay of an accepted signed message: a duplicate
    sender = start_sender(tmp_path, "station_a", learner.ns, items)
    assert sender.wait(60) == 0, sender.output()
    st = learner.wait_status(
        lambda s: s["accepted"] + s["rejected"] + s["duplicates"] == len(items),
        60,
        "every message accepted, rejected or a duplicate",
    )
    assert (st["accepted"], st["rejected"], st["duplicates"]) == (len(valid), len(forgeries), 1)
    assert st["store"]["last_seq"] == len(valid)  # nothing rejected was stored
    signing = st["signing"]
    assert signing["require_signed"] is True and signing["sources"] == ["station_a", "station_b"]
    assert (signing["verified"], signing["rejected"]) == (len(valid) + 1, len(forgeries))
    learner.rejected.wait_for(lambda m: len(m) >= len(forgeries), 20, "feedback/rejected reports")
    reports = learner.rejections()
    assert len(reports) == len(forgeries)
    for (kind, _, field, reason), report in zip(forgeries, reports):  # one topic: in order
        assert (report["kind"], report["field"]) == (kind, field), report
        assert reason in report["reason"], report
    learner.wait_status(
        lambda s: s["published"]["feedback_items"] == len(valid),
        30,
        "weights from the signed items",
    )


@pytest.mark.slow
def test_ingestion_continues_while_a_long_solve_runs(start_learner, ros_client: RosClient):
    from std_msgs.msg import String

    # a big world and unreachable tolerances: a constraints slice runs for its whole budget, and no
    # ingestion outlasts 600 s (a likelihood slice ends at its 2,000 iterations, within seconds)
    learner = start_learner(
        mdp="gridworld:14",
        solve_period=0.05,
        solve_time_budget=600.0,
        model="constraints",
        **NEVER_CONVERGES,
    )
    items = messages("gridworld:14", 250, seed=4)
    pubs = {
        k: ros_client.publisher(String, f"{learner.ns}/{TOPIC[k]}", FEEDBACK_QOS) for k in KINDS
    }
    for pub in pubs.values():
        ros_client.wait_for_subscribers(pub)
    by_topic = {t: pubs[t.split("/")[1]] for t in TOPIC.values()}
    for topic, text in items[:200]:
        by_topic[topic].publish(String(data=text))
    running = learner.wait_status(
        lambda s: s["accepted"] == 200 and s["solver"]["running"],
        60,
        "a solve running on the first 200 items",
    )
    solves_before = running["solver"]["solves"]
    for topic, text in items[200:]:
        by_topic[topic].publish(String(data=text))
    st = learner.wait_status(lambda s: s["accepted"] == 1000, 60, "all 1000 items accepted")
    # the slice that was running when the burst started is still the same one
    assert st["solver"]["running"] is True, st["solver"]
    assert st["solver"]["solves"] == solves_before, st["solver"]
    assert st["last_solve"] is None or st["last_solve"]["feedback_items"] <= 200


def test_parameters_refuse_bad_values(start_learner, ros_client: RosClient):
    from rclpy.parameter import Parameter

    learner = start_learner(solve_period=0.5, model="constraints")  # (rho and the cap are its own)
    results = ros_client.set_parameters(learner.name, [Parameter("l2", value=-5.0)])
    assert not results[0].successful and "l2" in results[0].reason
    results = ros_client.set_parameters(learner.name, [Parameter("rho", value=0.0)])
    assert not results[0].successful and "rho" in results[0].reason
    results = ros_client.set_parameters(learner.name, [Parameter("mdp", value="gridworld:3")])
    assert not results[0].successful and "read-only" in results[0].reason
    results = ros_client.set_parameters(learner.name, [Parameter("solve_period", value="fast")])
    assert not results[0].successful
    # nothing refused was applied: the defaults are still in place
    from feedback_irl_ros.core.solvers import SolverSettings

    assert ros_client.get_parameters(learner.name, ["l2", "rho", "solve_period"]) == [
        -1.0,
        SolverSettings().rho,
        0.5,
    ]
    results = ros_client.set_parameters(
        learner.name, [Parameter("l2", value=0.5), Parameter("multiplier_cap", value=0.0)]
    )
    assert all(r.successful for r in results)
    st = learner.wait_status(
        lambda s: s["solver"]["settings"]["l2"] == 0.5, 20, "the new l2 in the status"
    )
    assert st["solver"]["settings"]["multiplier_cap"] is None  # 0 = hard constraints


@pytest.mark.slow
def test_the_model_changes_at_run_time_with_a_clean_re_solve(
    start_learner, tmp_path, ros_client: RosClient
):
    from rclpy.parameter import Parameter

    # a budget that lets the clean re-solve converge in its first slice even on a loaded machine (the
    # assertion below looks at the first converged constraints slice, which must be that cold one)
    learner = start_learner(solve_period=0.3, solve_time_budget=30.0)
    start_sender(tmp_path, "station_m", learner.ns, messages("gridworld:8", 5))
    st = learner.wait_status(
        lambda s: (
            (s["last_solve"] or {}).get("status") == "CONVERGED"
            and s["last_solve"]["feedback_items"] == 20
        ),
        60,
        "a converged likelihood solve",
    )
    assert (
        st["solver"]["settings"]["model"] == "likelihood"
        and st["last_solve"]["model"] == "likelihood"
    )
    assert {n["kind"] for n in st["last_solve"]["noise"]} == {
        "demonstration",  # each demonstrating station's rationality and lapse rate
        "preference",
        "star_rating",
        "oracle",
    }
    assert st["solver"]["settings"]["l2"] == 0.001  # l2 < 0: the model's default
    (result,) = ros_client.set_parameters(learner.name, [Parameter("model", value="constraints")])
    assert result.successful, result.reason
    st = learner.wait_status(
        lambda s: (
            (s["last_solve"] or {}).get("model") == "constraints"
            and s["last_solve"]["status"] == "CONVERGED"
        ),
        60,
        "a converged constraints solve",
    )
    assert (
        st["last_solve"]["warm"] is False and st["last_solve"]["noise"] == []
    )  # a clean (cold) re-solve
    assert st["solver"]["settings"]["l2"] == 0.01
    (result,) = ros_client.set_parameters(learner.name, [Parameter("model", value="bayes")])
    assert not result.successful and "model" in result.reason


@pytest.mark.slow
def test_solve_now_and_diagnostics(start_learner, tmp_path, ros_client: RosClient):
    from std_srvs.srv import Trigger

    learner = start_learner(solve_period=3600.0)  # the timer never fires: only solve_now solves
    reply = ros_client.call(Trigger, f"{learner.name}/solve_now", Trigger.Request(), 30)
    assert not reply.success and "no feedback" in reply.message
    start_sender(tmp_path, "station_d", learner.ns, messages("gridworld:8", 2))
    learner.wait_status(lambda s: s["accepted"] == 8, 60, "8 accepted")
    assert learner.latest_status()["solver"]["solves"] == 0
    reply = ros_client.call(Trigger, f"{learner.name}/solve_now", Trigger.Request(), 60)
    assert reply.success and "8 items" in reply.message, reply.message
    learner.weights.wait_for(lambda m: m, 10, "weights after solve_now")
    diag = learner.diagnostics.wait_for(
        lambda msgs: [
            s
            for m in msgs
            for s in m.status
            if s.hardware_id == learner.name
            and any(kv.key == "accepted" and kv.value == "8" for kv in s.values)
        ],
        20,
        "diagnostics",
    )
    status = diag[-1]
    assert status.level in (b"\x00", b"\x01") and status.name.startswith("feedback_irl")
    keys = {kv.key for kv in status.values}
    assert {
        "accepted",
        "rejected",
        "solves",
        "last_status",
        "gradient_reward",  # the default model's words (constraints: primal and dual residuals)
        "gradient_noise",
        "conflicts",
        "solve_seconds",
        "warm",
    } <= keys


def test_default_start_learns_on_the_8x8_gridworld_and_stops_on_sigterm(ros_client, tmp_path):
    """Default parameters; two namespaces, two default stores; a second learner on a held store is refused."""
    from conftest import Learner

    ns = f"/t_default_{int(time.time()) % 10000}"
    env = ros_env(XDG_DATA_HOME=str(tmp_path / "xdg"))
    data = tmp_path / "xdg" / "feedback_irl_ros"

    def start(namespace: str, log: str, *params: str) -> NodeProcess:
        args = [
            "-m",
            "feedback_irl_ros.nodes.learner_node",
            "--ros-args",
            "-r",
            f"__ns:={namespace}",
        ]
        return NodeProcess([*args, *params], tmp_path / log, env=env)

    proc = start(ns, "default.log")
    other = start(f"{ns}_b", "other.log", "-p", "solver_process:=false")
    second = None
    learner, learner_b = Learner(ros_client, ns, proc), Learner(ros_client, f"{ns}_b", other)
    try:
        st = learner.wait_status(lambda s: True, 40, "the first status")
        assert st["mdp"]["spec"] == "gridworld:8" and st["mdp"]["n_states"] == 64
        assert st["node"] == f"{ns}/feedback_irl" and next(iter(st)) == "node"
        assert st["store"]["path"] == str(data / ns[1:] / "feedback_irl" / "feedback.sqlite3")
        st_b = learner_b.wait_status(lambda s: True, 40, "the other learner's first status")
        assert st_b["store"]["path"] == str(
            data / f"{ns[1:]}_b" / "feedback_irl" / "feedback.sqlite3"
        )
        # the same name again, so the same default store, which the first learner holds
        second = start(ns, "second.log", "-p", "solver_process:=false")
        assert second.wait(40) == 2, second.output()
        assert f"in use by {ns}/feedback_irl (pid {proc.pid})" in second.output()
        assert proc.returncode is None  # the first one is untouched
        proc.proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, proc.output()  # (a deadline against a hang, not a speed target)
        # the shutdown line comes from the node, under its name
        assert f"[{ns[1:]}.feedback_irl]: SIGTERM received: shutting down" in proc.output()
    finally:
        for p in (proc, other, second):
            if p is not None:
                p.stop()


@pytest.mark.slow
def test_sigint_stops_the_learner_cleanly_during_a_solve(start_learner, tmp_path):
    learner = start_learner(
        mdp="gridworld:14", solve_period=0.05, solve_time_budget=20.0, **NEVER_CONVERGES
    )
    start_sender(tmp_path, "station_e", learner.ns, messages("gridworld:14", 25))
    learner.wait_status(
        lambda s: s["accepted"] == 100 and s["solver"]["running"], 60, "a long solve"
    )
    code, how = learner.proc.stop(sigint_timeout=30)  # (a deadline against a hang)
    assert (code, how) == (0, "sigint"), learner.proc.output()
    assert "Traceback" not in learner.proc.output()


@pytest.mark.slow
def test_operator_sim_feeds_the_learner_and_evaluates_its_policy(
    start_learner, ros_client: RosClient, tmp_path
):
    from std_msgs.msg import String

    from feedback_irl_ros.nodes.ros_conversions import EVENT_QOS

    learner = start_learner(mdp="gridworld:5", solve_period=0.2, record_path=str(tmp_path / "bag"))
    evaluation = ros_client.subscribe(String, f"{learner.ns}/operator_sim/evaluation", EVENT_QOS)
    sim = NodeProcess(
        node_args(
            "operator_sim_node",
            learner.ns,
            mdp="gridworld:5",
            seed=3,
            demonstration_rate=20.0,
            preference_rate=100.0,
            star_rating_rate=40.0,
            oracle_rate=20,
            contradiction_fraction=0.05,
            max_messages=360,
            source="sim_station",
        ),
        tmp_path / "operator_sim.log",
    )
    try:
        st = learner.wait_status(
            lambda s: s["accepted"] == 360 and s["published"]["feedback_items"] == 360,
            90,
            "the operator's 360 messages learned from",
        )
        assert (
            st["rejected"] == 0
            and st["duplicates"] == 0
            and all(n > 0 for n in st["counts"].values())
        )
        reports = evaluation.wait_for(
            lambda msgs: [
                json.loads(m.data) for m in msgs if json.loads(m.data)["sent_total"] == 360
            ],
            30,
            "an evaluation of the final policy",
        )
        final = reports[-1]
        assert 0.0 <= final["misprediction"] <= 1.0 and np.isfinite(final["error"])
        assert sum(final["sent"].values()) == 360 and final["policies_received"] >= 1
        # the learner's converged weights are about as good as learning offline from what it received:
        # the mix of kinds among the 360 messages follows the timing, so the error itself varies
        # (0.00-0.31 over runs), and the likelihood model's local optima let the node's warm path and an
        # offline cold solve differ either way (measured: 0.14 against 0.25, 0.235 against 0.235)
        done = learner.wait_status(
            lambda s: (
                (s.get("last_solve") or {}).get("status") == "CONVERGED"
                and (s.get("last_solve") or {}).get("feedback_items") == 360
                and s["published"]["feedback_items"] == 360
            ),
            90,
            "a converged solve of the 360 messages",
        )
        count = done["published"]["count"]
        learner.weights.wait_for(lambda msgs: len(msgs) >= count, 30, "the published weights")
        theta = np.asarray(learner.weights.latest().data)
        learner.proc.stop()
        mdp = gridworld(5)
        offline = learn(
            mdp, load_feedback(tmp_path / "bag", mdp).items, SolverSettings(model="likelihood")
        )
        evaluator = PolicyEvaluator(mdp, true_reward(mdp, 3))
        node_error = evaluator.error(policy_for_reward(mdp, theta))["error"]
        offline_error = evaluator.error(policy_for_reward(mdp, offline.theta))["error"]
        assert node_error <= offline_error + 0.1, (node_error, offline_error)
        assert offline_error < 0.5  # a uniform policy: 0.77
    finally:
        code, how = sim.stop()
        assert (code, how) == (0, "sigint"), sim.output()


@pytest.mark.slow
def test_demo_runs_both_processes_and_writes_plots(tmp_path):
    import os

    session = int(os.environ["ROS_DOMAIN_ID"])
    other = 100 + (session - 100 + 50) % 101  # a domain of its own, like a user's run
    out = tmp_path / "demo"
    proc = NodeProcess(
        [
            "-m",
            "feedback_irl_ros.nodes.demo",
            "--duration",
            "8",
            "--out",
            str(out),
            "--domain-id",
            str(other),
            "--progress-every",
            "2",
            "--rate-scale",
            "3",
            "--mdp",
            "gridworld:5",
        ],
        tmp_path / "demo.log",
    )
    code = proc.wait(150)  # the 8 s count from the first accepted feedback (start-up waits)
    output = proc.output()
    proc.stop()
    assert code == 0, output
    lines = [line for line in output.splitlines() if line.startswith("[")]
    assert len(lines) >= 3 and "misprediction error" in lines[-1]
    assert "learner exit 0 (stopped by SIGINT)" in output
    for name in (
        "learning_curve.png",
        "reward_maps.png",
        "summary.json",
        "learner.log",
        "operator_sim.log",
    ):
        assert (out / name).is_file(), name
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_status"]["accepted"] > 20
    # the demo signs by default: every message of the operator verified, none rejected
    signing = summary["final_status"]["signing"]
    assert summary["signed"] is True and signing["require_signed"] is True
    assert signing["verified"] >= summary["final_status"]["accepted"] and signing["rejected"] == 0
    assert signing["sources"] == ["operator_sim"]
    assert summary["bag"]["messages"] > summary["final_status"]["accepted"]
    assert summary["bag"]["complete"] is True
