"""Query suggestions without ROS: the learner's rounds and counts, the wire forms, ``suggest``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from feedback_irl_ros.__main__ import main
from feedback_irl_ros.core import gridworld
from feedback_irl_ros.io.feedback_files import encode_feedback_line
from feedback_irl_ros.io.messages import MessageError, parse_message
from feedback_irl_ros.io.queries import (
    encode_suggestions,
    parse_query_candidates,
    validate_suggestions,
)
from feedback_irl_ros.io.schemas import load_schema
from feedback_irl_ros.learner import LearnerConfig, LearnerCore
from feedback_irl_ros.learner.backends import ProcessSolver
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(120)


def _batch(texts: list[str]) -> list[tuple[str, int]]:
    return [(t, time.time_ns()) for t in texts]


def _solved_core(k: int = 4) -> tuple[LearnerCore, FeedbackGenerator]:
    mdp = gridworld(4)
    gen = FeedbackGenerator(mdp, true_reward(mdp, 7), np.random.default_rng(7), max_stars=5)
    core = LearnerCore(mdp, LearnerConfig(solve_time_budget=30.0, max_stars=5, query_count=k))
    core.ingest("demonstration", _batch(gen.make("demonstration", 2)))
    core.ingest("preference", _batch(gen.make("preference", 20)))
    core.ingest("star_rating", _batch(gen.make("star_rating", 10)))
    for _ in range(10):
        outcome = core.solve_step()
        if outcome is not None and outcome.converged:
            break
    assert outcome is not None and outcome.converged
    return core, gen


def _answer(query: dict, gen: FeedbackGenerator, n: int) -> tuple[str, str]:
    """An honest answer to a suggested query, carrying its id."""
    theta = gen.theta
    segs = query["segments"]
    counts = [gen.labeller.mdp.features[s["states"]].sum(axis=0) for s in segs]
    body: dict = {"id": f"answer-{n}", "query_id": query["id"]}
    if query["kind"] == "preference":
        first = counts[0] @ theta >= counts[1] @ theta
        body["preferred"], body["rejected"] = (segs[0], segs[1]) if first else (segs[1], segs[0])
        return "preference", json.dumps(body)
    body["segment"], body["stars"] = segs[0], 3
    return "star_rating", json.dumps(body)


def test_a_round_follows_a_solution_and_answers_are_counted():
    core, gen = _solved_core(k=4)
    try:
        assert core.queries.pending and core.status()["queries"]["scoring"]
        steps = 0
        batch = None
        while batch is None:
            batch = core.queries.step(0.0)  # one bounded step per call
            steps += 1
        assert steps >= 3
        doc = json.loads(encode_suggestions(batch))
        validate_suggestions(doc)
        assert len(doc["queries"]) == 4 and doc["feedback_items"] == core.n_items
        status = core.status()["queries"]
        assert (status["suggested"], status["answered"], status["outstanding"]) == (4, 0, 4)
        kind, text = _answer(doc["queries"][0], gen, 0)
        assert core.ingest(kind, _batch([text])).accepted == 1
        kind, text = _answer({**doc["queries"][1], "id": "q-not-suggested"}, gen, 1)
        assert core.ingest(kind, _batch([text])).accepted == 1
        status = core.status()["queries"]
        assert (status["answered"], status["outstanding"], status["unknown_answers"]) == (1, 3, 1)
        # the next solution's round replaces the batch: the 3 unanswered queries expire
        for _ in range(10):
            outcome = core.solve_step()
            if outcome is not None and outcome.converged:
                break
        assert core.queries.pending
        while core.queries.step(1.0) is None:
            pass
        status = core.status()["queries"]
        assert (status["suggested"], status["expired"], status["rounds"]) == (8, 3, 2)
    finally:
        core.close()


@pytest.mark.slow
def test_a_round_is_scored_in_a_worker_process_beside_the_solver_process():
    mdp = gridworld(4)
    gen = FeedbackGenerator(mdp, true_reward(mdp, 7), np.random.default_rng(7))
    core = LearnerCore(
        mdp, LearnerConfig(solve_time_budget=30.0, query_count=3), solver=ProcessSolver(mdp)
    )
    try:
        assert core.queries.status()["in_process"]
        core.ingest("demonstration", _batch(gen.make("demonstration", 2)))
        core.ingest("preference", _batch(gen.make("preference", 20)))
        outcome = core.solve_step()
        while outcome is not None and not outcome.converged:
            outcome = core.solve_step()
        assert core.queries.pending
        deadline = time.monotonic() + 60.0
        batch = None
        while batch is None and time.monotonic() < deadline:
            batch = core.queries.step(0.05)  # collects; the worker scores
            assert core.queries._job is None  # no scoring step runs in the caller's thread
            time.sleep(0.05)
        assert batch is not None, core.queries.status()
        validate_suggestions(json.loads(encode_suggestions(batch)))
        status = core.status()["queries"]
        assert (status["suggested"], status["rounds"], status["last_error"]) == (3, 1, None)
        pid = core.queries._proc.pid
    finally:
        core.close()
    assert core.queries._proc is None and pid > 0


def test_close_ends_a_scoring_worker_whose_sender_is_stuck():
    """A sender thread blocked on a full pipe holds the send lock for good (its worker waits to send a
    result nobody collects): close() does not wait for the lock past its timeout, it ends the worker."""
    import threading

    from feedback_irl_ros.learner.queries import QueryBook

    book = QueryBook(gridworld(4), process=True, eager=False)
    book._send(None)  # start the worker
    proc = book._proc
    assert proc is not None and proc.is_alive()
    held, release = threading.Event(), threading.Event()

    def stuck_sender() -> None:
        with book._send_lock:
            held.set()
            release.wait(10.0)

    sender = threading.Thread(target=stuck_sender, daemon=True)
    sender.start()
    assert held.wait(10.0)
    try:
        book.close(timeout=0.5)
        # closed while the sender still holds the lock (it used to wait for the sender)
        assert book._send_lock.locked() and not proc.is_alive() and book._proc is None
    finally:
        release.set()
        sender.join(10.0)


def test_no_round_when_suggestions_are_off_or_the_model_has_no_posterior():
    mdp = gridworld(3, horizon=5)
    gen = FeedbackGenerator(mdp, true_reward(mdp, 1), np.random.default_rng(1))
    for config in (
        LearnerConfig(query_count=0),
        LearnerConfig(
            settings=LearnerConfig.solver_settings(
                l2=-1, rho=30, multiplier_cap=10, eps_abs=1e-4, eps_rel=1e-4, model="constraints"
            )
        ),
    ):
        core = LearnerCore(mdp, config)
        try:
            core.ingest("demonstration", _batch(gen.make("demonstration", 1)))
            core.ingest("preference", _batch(gen.make("preference", 5)))
            assert core.solve_step() is not None
            assert not core.queries.pending
        finally:
            core.close()


def test_schemas_take_query_ids_and_describe_suggestions():
    mdp = gridworld(3, horizon=4)
    body = {
        "preferred": {"states": [0, 1], "actions": [3, 4]},
        "rejected": {"states": [2, 2], "actions": [4, 4]},
        "query_id": "q1-0",
    }
    assert parse_message("preference", json.dumps(body), mdp).query_id == "q1-0"
    rating = {"segment": {"states": [4], "actions": []}, "stars": 2, "query_id": "q1-1"}
    assert parse_message("star_rating", json.dumps(rating), mdp).query_id == "q1-1"
    with pytest.raises(MessageError) as err:
        parse_message("preference", json.dumps({**body, "query_id": ""}), mdp)
    assert err.value.field == "query_id"
    for example in load_schema("query_suggestions")["examples"]:
        validate_suggestions(example)
    with pytest.raises(MessageError) as err:
        validate_suggestions(
            {
                "queries": [{"id": "x", "kind": "vote", "segments": [], "score": 1}],
                "feedback_items": 3,
            }
        )
    assert err.value.field.startswith("queries[0]")
    for example in load_schema("query_candidates")["examples"]:
        segments = parse_query_candidates(json.dumps(example), gridworld(3))
        assert [s.segment_id for s in segments] == ["arm-wave", "arm-rest"]
        assert all(s.source == "station-a" for s in segments)
    bad = {"segments": [{"id": "a", "segment": {"states": [99], "actions": [0]}}]}
    with pytest.raises(MessageError) as err:
        parse_query_candidates(json.dumps(bad), gridworld(3))
    assert err.value.field == "segments[0].segment.states[0]"


@pytest.fixture(scope="module")
def example_feedback(tmp_path_factory) -> Path:
    mdp = gridworld(5)
    gen = FeedbackGenerator(mdp, true_reward(mdp, 3), np.random.default_rng(3), max_stars=4)
    lines = []
    for kind, n in (("demonstration", 2), ("preference", 30), ("star_rating", 12)):
        lines += [encode_feedback_line(kind, json.loads(t)) for t in gen.make(kind, n)]
    path = tmp_path_factory.mktemp("suggest") / "fb.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_suggest_writes_the_topics_json(example_feedback: Path, tmp_path: Path, capsys):
    out = tmp_path / "queries.json"
    candidates = tmp_path / "candidates.json"
    candidates.write_text(
        json.dumps(
            {
                "segments": [
                    {"id": f"c{i}", "segment": {"states": [i, i + 1], "actions": [3, 4]}}
                    for i in range(6)
                ],
                "source": "desk",
            }
        )
    )
    argv = ["suggest", "gridworld:5", str(example_feedback), "--k", "6", "--out", str(out)]
    assert main([*argv, "--seed", "1", "--candidates", str(candidates)]) == 0
    doc = json.loads(out.read_text())
    validate_suggestions(doc)
    assert len(doc["queries"]) == 6 and doc["feedback_items"] == 44
    assert {q["kind"] for q in doc["queries"]} <= {"preference", "star_rating"}
    assert doc["levels"] == [1, 2, 3, 4]
    assert doc["candidates"] > 6
    # preferences only, by volume removal, to standard output
    assert main(["suggest", "gridworld:5", str(example_feedback), "--kinds", "preference",
                 "--scorer", "volume_removal", "--k", "3"]) == 0  # fmt: skip
    printed = json.loads(capsys.readouterr().out)
    assert printed["scorer"] == "volume_removal"
    assert [q["kind"] for q in printed["queries"]] == ["preference"] * 3


@pytest.mark.slow
def test_suggest_reads_a_bag(tmp_path: Path):
    bag = Path(__file__).resolve().parents[2] / "bags" / "mixed"
    out = tmp_path / "q.json"
    assert main(["suggest", "gridworld:8", str(bag), "--k", "4", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    validate_suggestions(doc)
    assert len(doc["queries"]) == 4 and doc["feedback_items"] > 0


def test_suggest_refuses_the_constraints_model_and_bad_candidates(
    example_feedback: Path, tmp_path: Path, capsys
):
    argv = ["suggest", "gridworld:5", str(example_feedback)]
    assert main([*argv, "--model", "constraints"]) == 2
    assert "likelihood" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps({"segments": [{"id": "a", "segment": {"states": [99], "actions": [0]}}]})
    )
    assert main([*argv, "--candidates", str(bad)]) == 2
    assert "segments[0].segment.states[0]" in capsys.readouterr().err
    assert main([*argv, "--k", "0"]) == 2
    assert "k: must be >= 1" in capsys.readouterr().err
