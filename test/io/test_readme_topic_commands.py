"""The documented `ros2 topic pub` examples are valid feedback; its `ros2 topic echo` commands print whole messages."""

from __future__ import annotations

import types
from pathlib import Path

import pytest

from feedback_irl_ros.core import gridworld

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]
KINDS = ("demonstration", "preference", "star_rating", "oracle")


# ----------------------------------------------------------------------------- docs/ros_interface.md (node interface)
def _doc_commands(
    prefix: str, names: tuple[str, ...] = ("README.md", "docs/ros_interface.md")
) -> list[list[str]]:
    """The command lines that start with ``prefix`` in the documents ``names``, split as a shell does."""
    import shlex

    text = "\n".join((REPO / name).read_text(encoding="utf-8") for name in names).replace(
        "\\\n", " "
    )
    return [
        shlex.split(line.strip()) for line in text.splitlines() if line.strip().startswith(prefix)
    ]


def test_documented_topic_pub_examples_are_valid_feedback():
    import yaml

    from feedback_irl_ros.io.messages import MessageError, parse_message

    mdp = gridworld(8)
    commands = _doc_commands("ros2 topic pub", ("docs/ros_interface.md", "README.md"))
    assert len(commands) == 6  # 5 in docs/ros_interface.md, then the README's one
    outcomes = []
    for argv in commands:
        type_index = argv.index("std_msgs/msg/String")
        topic, values = argv[type_index - 1], argv[type_index + 1]
        assert argv[:3] == ["ros2", "topic", "pub"] and "--once" in argv
        assert argv[argv.index("--wait-matching-subscriptions") + 1] == "1"
        fields = yaml.safe_load(values)  # what `ros2 topic pub` does with the values argument
        assert set(fields) == {"data"} and isinstance(fields["data"], str)
        kind = topic.rsplit("/", 1)[1]
        try:
            parse_message(kind, fields["data"], mdp)
            outcomes.append((kind, "ok"))
        except MessageError as exc:
            outcomes.append((kind, f"{exc.field}: {exc.reason}"))
    assert outcomes[:4] == [(k, "ok") for k in KINDS]
    assert outcomes[4] == (
        "preference",
        "preferred.states[0]: state index 64 out of range [0, 64)",
    )
    assert outcomes[5] == ("preference", "ok")


def test_documented_topic_echo_commands_print_whole_messages():
    commands = _doc_commands("ros2 topic echo")
    assert len(commands) >= 4
    for argv in commands:
        # without it, ros2 topic echo cuts strings and arrays after 128 characters / elements
        assert "--full-length" in argv or "-f" in argv, argv


# ----------------------------------------------------------------------------- documented samples vs the real output
def _json_sample(heading: str) -> dict:
    """The first ```json block after ``heading`` in docs/ros_interface.md."""
    import json

    text = (REPO / "docs" / "ros_interface.md").read_text(encoding="utf-8")
    start = text.index("```json", text.index(heading)) + len("```json")
    return json.loads(text[start : text.index("```", start)])


def _keys(value, path: str = "") -> list[tuple[str, list[str]]]:
    """Every dict's path and keys in order, the first element of each list standing for all."""
    if isinstance(value, dict):
        out = [(path, list(value))]
        for key, item in value.items():
            out += _keys(item, f"{path}.{key}")
        return out
    if isinstance(value, list) and value:
        return _keys(value[0], f"{path}[]")
    return []


def test_the_rejected_message_sample_is_what_the_learner_publishes():
    import yaml

    from feedback_irl_ros.learner import LearnerCore

    (bad,) = [argv for argv in _doc_commands("ros2 topic pub") if "bad-1" in argv[-1]]
    text = yaml.safe_load(bad[-1])["data"]  # what the learner receives from that command
    core = LearnerCore(gridworld(8))
    try:
        (rejection,) = core.ingest("preference", [(text, 1)]).rejections
    finally:
        core.close()
    real = rejection.as_dict("/feedback/preference")
    sample = _json_sample("### `feedback/rejected` (out)")
    assert list(sample) == list(real)
    assert {k: v for k, v in sample.items() if k != "stamp"} == {
        k: v for k, v in real.items() if k != "stamp"
    }


def test_the_status_sample_has_the_keys_of_a_real_status(tmp_path):
    import numpy as np

    from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
    from feedback_irl_ros.learner import LearnerConfig, LearnerCore
    from feedback_irl_ros.learner.status import conflict_json, node_status
    from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

    mdp = gridworld(3)
    gen = FeedbackGenerator(mdp, true_reward(mdp, 0), np.random.default_rng(0), source="station-a")
    store = FeedbackStore(tmp_path / "fb.sqlite3", MDPSignature.from_mdp(mdp))
    core = LearnerCore(mdp, LearnerConfig(solve_time_budget=30.0), store=store)
    try:
        for kind, n in (
            ("demonstration", 2),
            ("preference", 6),
            ("star_rating", 3),
            ("oracle", 2),
        ):
            core.ingest(kind, [(text, 1) for text in gen.make(kind, n)])
        assert core.solve_step(force=True) is not None
        real = node_status("/feedback_irl", core.status(), None)
    finally:
        core.close()
    sample = _json_sample("### `learner_status` (out)")
    assert next(iter(sample)) == next(iter(real)) == "node"
    real_keys = dict(_keys(real))
    for path, keys in _keys(sample):
        if (
            path == ".last_solve.conflicts[]"
        ):  # the likelihood model's conflicts (there may be none here)
            conflict = types.SimpleNamespace(
                kind="preference",
                index=0,
                item_id="x",
                multiplier=None,
                probability=0.1,
                error_probability=0.9,
            )
            assert keys == list(conflict_json(conflict)), path
        elif path in real_keys:
            assert keys == real_keys[path], path
        else:
            assert path == ".recording", path  # null in the real status above


def test_the_solve_now_sample_is_what_the_learner_answers():
    from feedback_irl_ros.core.solvers import SolveStatus
    from feedback_irl_ros.learner.status import slice_summary

    text = (REPO / "docs" / "ros_interface.md").read_text(encoding="utf-8")
    reply = text[text.index("Trigger_Response(success=True, message='") :].split("'")[1]
    status = _json_sample("### `learner_status` (out)")
    # the reply of a slice like the one in the status sample: its items and its one conflict
    last = status["last_solve"]
    assert last["model"] == "likelihood"
    result = types.SimpleNamespace(
        model="likelihood",
        status=SolveStatus.CONVERGED,
        iterations=last["iterations"],
        seconds=0.124,
        gradient_noise=last["gradient_noise"],
        gradient_reward=last["gradient_reward"],
        conflicts=[object()] * status["last_solve"]["n_conflicts"],
        n_conflicts=status["last_solve"]["n_conflicts"],
        resumable=False,
    )
    assert reply == slice_summary(result, status["accepted"], "previous", True)
