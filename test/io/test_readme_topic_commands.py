"""The README's `ros2 topic pub` examples are valid feedback; its `ros2 topic echo` commands print whole messages."""

from __future__ import annotations

from pathlib import Path

import pytest

from feedback_irl_ros.core import gridworld

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]
KINDS = ("demonstration", "preference", "star_rating", "oracle")


# ----------------------------------------------------------------------------- README.md (node interface)
def _doc_commands(prefix: str) -> list[list[str]]:
    import shlex

    text = (REPO / "README.md").read_text(encoding="utf-8").replace("\\\n", " ")
    return [
        shlex.split(line.strip()) for line in text.splitlines() if line.strip().startswith(prefix)
    ]


def test_documented_topic_pub_examples_are_valid_feedback():
    import yaml

    from feedback_irl_ros.io.messages import MessageError, parse_message

    mdp = gridworld(8)
    commands = _doc_commands("ros2 topic pub")
    assert len(commands) == 5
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


def test_documented_topic_echo_commands_print_whole_messages():
    commands = _doc_commands("ros2 topic echo")
    assert len(commands) >= 4
    for argv in commands:
        # without it, ros2 topic echo cuts strings and arrays after 128 characters / elements
        assert "--full-length" in argv or "-f" in argv, argv
