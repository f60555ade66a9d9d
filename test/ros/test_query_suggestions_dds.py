"""Query suggestions over DDS: latched after a solution, answers counted, the operator sim's loop.

Every learner runs as its own process in this session's private ROS domain (``conftest.py``).
Assertions are on what the node reports (counts, ids), never on wall-clock speed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import NodeProcess, RosClient, node_args, start_sender

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.io.queries import validate_suggestions
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(180)


def _feedback(n_pref: int, seed: int = 0) -> list[tuple[str, str]]:
    mdp = gridworld(5)
    gen = FeedbackGenerator(mdp, true_reward(mdp, seed), np.random.default_rng(seed), max_stars=5)
    return [("feedback/demonstration", t) for t in gen.make("demonstration", 2)] + [
        ("feedback/preference", t) for t in gen.make("preference", n_pref)
    ]


@pytest.mark.slow
def test_suggestions_are_latched_after_a_solution_and_answers_are_counted(
    start_learner, ros_client: RosClient, tmp_path
):
    from std_msgs.msg import String

    from feedback_irl_ros.nodes.ros_conversions import FEEDBACK_QOS, LATCHED_QOS

    learner = start_learner(mdp="gridworld:5", solve_period=0.2, query_count=5)
    start_sender(tmp_path, "station_q", learner.ns, _feedback(15))
    st = learner.wait_status(
        lambda s: s["queries"]["suggested"] >= 5, 90, "a batch of suggestions"
    )
    assert st["queries"]["outstanding"] == 5
    # a subscriber that joins now gets the batch: the topic is latched
    late = ros_client.subscribe(String, f"{learner.ns}/query_suggestions", LATCHED_QOS)
    got = late.wait_for(lambda m: m, 20, "latched query_suggestions")
    doc = json.loads(got[-1].data)
    validate_suggestions(doc)
    assert len(doc["queries"]) == 5 and doc["feedback_items"] == 17
    # answer the first query (any answer counts; this one prefers the first segment)
    query = doc["queries"][0]
    body = {"id": "answer-0", "query_id": query["id"]}
    if query["kind"] == "preference":
        body.update(preferred=query["segments"][0], rejected=query["segments"][1])
        topic = "feedback/preference"
    else:
        body.update(segment=query["segments"][0], stars=2)
        topic = "feedback/star_rating"
    pub = ros_client.publisher(String, f"{learner.ns}/{topic}", FEEDBACK_QOS)
    ros_client.wait_for_subscribers(pub)
    pub.publish(String(data=json.dumps(body)))
    st = learner.wait_status(lambda s: s["queries"]["answered"] == 1, 30, "the answer counted")
    assert st["accepted"] == 18 and st["rejected"] == 0


@pytest.mark.slow
def test_the_operator_sim_answers_the_suggestions(start_learner, tmp_path):
    learner = start_learner(mdp="gridworld:5", solve_period=0.2, query_count=5)
    start_sender(tmp_path, "station_seed", learner.ns, _feedback(5, seed=3))
    sim = NodeProcess(
        node_args(
            "operator_sim_node",
            learner.ns,
            mdp="gridworld:5",
            seed=3,
            max_stars=5,
            demonstration_rate=0.0,
            oracle_rate=0.0,
            preference_rate=20.0,
            star_rating_rate=20.0,
            contradiction_fraction=0.2,
            answer_suggestions=True,
        ),
        tmp_path / "operator_sim.log",
    )
    try:
        st = learner.wait_status(
            lambda s: s["queries"]["answered"] >= 12 and s["queries"]["rounds"] >= 3,
            120,
            "three rounds and a dozen answered suggestions",
        )
        # every message the sim sent answers a query: nothing beyond the seed feedback is invented
        assert st["accepted"] == 7 + st["queries"]["answered"] + st["queries"]["unknown_answers"]
        assert st["queries"]["unknown_answers"] == 0 and st["rejected"] == 0
    finally:
        code, how = sim.stop()
        assert (code, how) == (0, "sigint"), sim.output()
