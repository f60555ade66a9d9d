"""The learner node built in a private rclpy context, its callbacks called by hand.

Publishers are replaced by recorders, so nothing depends on discovery or timing;
also the node's ``main()`` arguments and the documentation.s service-call and
parameter-refusal outputs, which need the ROS types and a node.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.core.solvers import DEFAULT_MODEL, MODEL_L2
from feedback_irl_ros.io.bag import serialize_string
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner.parameters import PARAMETERS
from feedback_irl_ros.learner.startup import StartupError
from feedback_irl_ros.nodes import learner_node
from feedback_irl_ros.nodes.learner_node import LearnerNode

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- the node, callbacks by hand
class _Recorder:
    def __init__(self) -> None:
        self.messages: list = []

    def publish(self, msg: Any) -> None:
        self.messages.append(msg)


def _node(ctx, tmp_path: Path, **params: Any):
    from rclpy.parameter import Parameter

    params.setdefault("store_path", "none")
    params.setdefault("mdp", "gridworld:4")
    params.setdefault(
        "solver_process", False
    )  # a worker process per node would only slow these tests down
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = LearnerNode(context=ctx, parameter_overrides=overrides, namespace="/unit")
    node._pub = {k: _Recorder() for k in node._pub}
    return node


@contextmanager
def _node_with_params_file(params: Path, namespace: str) -> Iterator[LearnerNode]:
    """A learner in a context of its own, started with ``--ros-args --params-file params``."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(
        context=ctx,
        args=["x", "--ros-args", "--params-file", str(params)],
        signal_handler_options=SignalHandlerOptions.NO,
    )
    try:
        node = LearnerNode(context=ctx, namespace=namespace)
        try:
            yield node
        finally:
            node.close()
            node.destroy_node()
    finally:
        ctx.try_shutdown()


@contextmanager
def _running_node(ctx, tmp_path: Path, **params: Any) -> Iterator[LearnerNode]:
    """``_node``, closed and destroyed when the block ends (however it ends)."""
    node = _node(ctx, tmp_path, **params)
    try:
        yield node
    finally:
        node.close()
        node.destroy_node()


def test_node_callbacks_validate_ingest_solve_and_publish(rcl_context, tmp_path, generator):
    from std_srvs.srv import Trigger

    with _running_node(rcl_context, tmp_path, solve_time_budget=20.0, solver_process=True) as node:
        assert node.core.status()["solver"]["backend"] == "process"
        cb = node._feedback_callback("preference")
        for text in generator.make("preference", 5):
            cb(serialize_string(text), {"received_timestamp": time.time_ns()})
        cb(serialize_string("garbage"), {})
        cb(b"\x07\x07\x07\x07", {})  # not CDR at all
        assert node.core.counts()["preference"] == 5
        rejected = [json.loads(m.data) for m in node._pub["feedback/rejected"].messages]
        assert [r["field"] for r in rejected] == ["(root)", "(root)"]
        assert (
            rejected[0]["topic"] == "/unit/feedback/preference"
            and "invalid JSON" in rejected[0]["reason"]
        )
        assert "encapsulation" in rejected[1]["reason"]
        response = node._on_solve_now(Trigger.Request(), Trigger.Response())
        assert response.success and "converged" in response.message
        (weights,) = node._pub["reward_weights"].messages
        (policy,) = node._pub["policy"].messages
        assert [(d.label, d.size, d.stride) for d in weights.layout.dim] == [("feature", 16, 16)]
        assert [(d.label, d.size, d.stride) for d in policy.layout.dim] == [
            ("t", 20, 1600),
            ("s", 16, 80),
            ("a", 5, 5),
        ]
        status = json.loads(node._pub["learner_status"].messages[-1].data)
        assert (
            status["node"] == "/unit/feedback_irl"
            and status["accepted"] == 5
            and status["rejected"] == 2
        )
        node._on_diagnostics_tick()
        (diag,) = node._pub["/diagnostics"].messages[-1].status
        assert (
            diag.level == b"\x01" and "rejected" in diag.message
        )  # WARN: rejections in the last 10 s
        assert diag.hardware_id == "/unit/feedback_irl"
        keys = {kv.key for kv in diag.values}
        assert {
            "accepted",
            "rejected",
            "last_status",
            "gradient_reward",  # the default model's words
            "conflicts",
            "warm",
        } <= keys


def test_node_refuses_to_publish_non_finite(rcl_context, tmp_path):
    with _running_node(rcl_context, tmp_path) as node:
        node._publish_outputs(np.array([np.nan] * 16), np.zeros((20, 16, 5)))
        assert node._pub["reward_weights"].messages == [] and node._pub["policy"].messages == []


def test_solve_now_without_feedback(rcl_context, tmp_path):
    from std_srvs.srv import Trigger

    with _running_node(rcl_context, tmp_path) as node:
        response = node._on_solve_now(Trigger.Request(), Trigger.Response())
        assert not response.success and "no feedback" in response.message


@pytest.mark.parametrize(
    "name,value,ok,reason",
    [
        ("l2", -5.0, False, "l2"),
        ("l2", -1.0, True, ""),  # -1: the model's default
        ("l2", -0.5, False, "l2: must be -1 or in [0, 1e6]"),
        ("l2", 2, True, ""),  # an integer is taken as the same double
        ("eps_abs", "1e-4", True, ""),  # `ros2 param set ... eps_abs 1e-4` sends a string
        ("solve_period", 2, True, ""),
        ("model", "constraints", True, ""),
        ("model", "bayes", False, "model"),
        ("l2", "abc", False, "type"),  # rclpy refuses a string that is no number before our check
        ("rho", 0.0, False, "rho"),
        ("solve_period", 0.0, False, "solve_period"),
        ("solve_period", 0.5, True, ""),
        ("solve_time_budget", float("nan"), False, "solve_time_budget"),
        ("multiplier_cap", -1.0, True, ""),  # <= 0: hard constraints
        ("multiplier_cap", 5.0, True, ""),
        ("eps_abs", 2.0, False, "eps_abs"),
        ("max_stars", 0, False, "max_stars"),
        ("max_stars", 5.5, False, "type"),  # rclpy refuses the type before our check
        ("mdp", "gridworld:3", False, "read-only"),
        ("store_path", "/tmp/x", False, "read-only"),
    ],
)
def test_parameters_are_validated_on_set(rcl_context, tmp_path, name, value, ok, reason):
    from rclpy.parameter import Parameter

    with _running_node(rcl_context, tmp_path) as node:
        (result,) = node.set_parameters([Parameter(name, value=value)])
        assert result.successful is ok, result.reason
        assert reason.lower() in result.reason.lower()
        if ok and PARAMETERS[name].type == "double":
            # a double stays a double: the value and what `ros2 param describe` reports
            assert node.get_parameter(name).type_ == Parameter.Type.DOUBLE
            assert node.get_parameter(name).value == float(value)
        if PARAMETERS[name].type == "double":
            (descriptor,) = node.describe_parameters([name])
            assert descriptor.type == Parameter.Type.DOUBLE.value  # also after a refusal
        if ok and name == "multiplier_cap":  # the constraints model's: the default model has none
            assert node.core.config.settings.model == DEFAULT_MODEL == "likelihood"
            assert node.core.config.settings.multiplier_cap is None
            (result,) = node.set_parameters([Parameter("model", value="constraints")])
            assert node.core.config.settings.multiplier_cap == (None if value <= 0 else value)
        if ok and name == "solve_period":
            assert node._solve_timer.timer_period_ns == int(value * 1e9)
        if ok and name == "l2":
            assert node.core.config.settings.l2 == (2.0 if value > 0 else MODEL_L2[DEFAULT_MODEL])
        if ok and name == "model":
            assert node.core.config.settings.model == value


def test_every_parameter_has_a_description(rcl_context, tmp_path):
    with _running_node(rcl_context, tmp_path) as node:
        names = [
            "mdp",
            "model",
            "solve_period",
            "solve_time_budget",
            "l2",
            "rho",
            "multiplier_cap",
            "eps_abs",
            "eps_rel",
            "max_stars",
            "store_path",
            "record_path",
        ]
        for desc in node.describe_parameters(names):
            assert desc.description, desc.name
        ranged = {
            d.name
            for d in node.describe_parameters(names)
            if d.floating_point_range or d.integer_range
        }
        assert {"solve_period", "l2", "rho", "eps_abs", "max_stars"} <= ranged


@pytest.mark.parametrize(
    "params,match",
    [
        ({"mdp": "nowhere.npz"}, "no such file"),
        ({"l2": -5.0}, "l2"),
        ({"eps_abs": 0.0, "eps_rel": 0.0}, "eps_abs"),
    ],
)
def test_node_startup_errors(rcl_context, tmp_path, params, match):
    with pytest.raises(StartupError, match=match):
        _node(rcl_context, tmp_path, **params)


def test_start_values_of_a_double_are_doubles(rcl_context, tmp_path):
    from rclpy.parameter import Parameter

    # what `-p solve_period:=2`, `solve_period: 2` in a file and a string `1e-4` give the node
    with _running_node(rcl_context, tmp_path, solve_period=2, eps_abs="1e-4", l2=0) as node:
        for name, value in (("solve_period", 2.0), ("eps_abs", 1e-4), ("l2", 0.0)):
            parameter = node.get_parameter(name)
            assert parameter.type_ == Parameter.Type.DOUBLE and parameter.value == value, name
            (descriptor,) = node.describe_parameters([name])
            assert descriptor.type == Parameter.Type.DOUBLE.value
        assert node._solve_timer.timer_period_ns == 2_000_000_000


@pytest.mark.parametrize(
    "params,message",
    [
        ({"l2": -5.0}, "invalid parameter l2: must be -1 or in [0, 1e6], got -5.0"),
        ({"eps_abs": "fast"}, "invalid parameter eps_abs: must be a number, got 'fast'"),
        ({"max_stars": 2.5}, "invalid parameter max_stars: must be an integer, got 2.5"),
        ({"model": "bayes"}, "invalid parameter model: must be one of constraints, likelihood"),
    ],
)
def test_a_bad_start_value_is_one_plain_reason(rcl_context, tmp_path, params, message):
    with pytest.raises(StartupError) as raised:
        _node(rcl_context, tmp_path, **params)
    assert str(raised.value).startswith(message)
    assert raised.value.logger_name == "unit.feedback_irl"  # reported under the node's name


def test_unknown_names_in_a_params_file_are_reported_with_the_known_ones(tmp_path, capfd):

    params = tmp_path / "learner.yaml"
    params.write_text(
        "/**:\n  ros__parameters:\n    solve_perod: 2.0\n    store_path: none\n"
        "    solver_process: false\n    mdp: gridworld:3\n    frobnicate: 1\n"
    )
    with _node_with_params_file(params, "/typo") as node:
        assert node.get_parameter("solve_period").value == 1.0  # the typo changed nothing
    (line,) = [ln for ln in capfd.readouterr().err.splitlines() if "unknown parameter" in ln]
    assert "[typo.feedback_irl]" in line
    assert (
        "ignoring unknown parameters frobnicate, solve_perod (did you mean solve_period?)" in line
    )
    assert line.endswith(", ".join(spec for spec in PARAMETERS))


def test_the_old_shared_store_belongs_to_the_learner_ros2_run_starts():
    from feedback_irl_ros.learner.startup import LEGACY_STORE_OWNER

    assert LEGACY_STORE_OWNER == "/" + learner_node.NODE_NAME


def test_node_refuses_a_store_of_another_mdp(rcl_context, tmp_path):
    path = tmp_path / "fb.sqlite3"
    FeedbackStore(path, MDPSignature.from_mdp(gridworld(3))).close()
    with pytest.raises(StartupError, match="different MDP"):
        _node(rcl_context, tmp_path, store_path=str(path))


def test_params_file_configures_the_node(tmp_path):

    text = (
        (REPO / "config" / "learner.yaml")
        .read_text()
        .replace('store_path: "default"', 'store_path: "none"')
    )
    text = text.replace("solve_period: 1.0", "solve_period: 2.5").replace(
        'mdp: "gridworld:8"', 'mdp: "gridworld:3"'
    )
    params = tmp_path / "learner.yaml"
    params.write_text(text)
    with _node_with_params_file(params, "/somewhere") as node:
        assert node.get_parameter("solve_period").value == 2.5
        assert node.core.mdp.n_states == 9 and node.core.store is None
        assert node.get_parameter("multiplier_cap").value == 10.0  # the file's value, kept
        assert node.core.config.settings.model == "likelihood"  # which has no multiplier cap


def test_main_help_and_bad_arguments(capsys):
    assert learner_node.main(["--help"]) == 0
    assert "--ros-args" in capsys.readouterr().out
    assert learner_node.main(["--bogus"]) == 2


def test_documented_service_call_output_is_what_ros2_service_call_prints():
    from std_srvs.srv import Trigger

    text = (REPO / "docs" / "ros_interface.md").read_text(encoding="utf-8")
    # ros2service's call verb prints the request and the response with %r
    assert f"# requester: making request: {Trigger.Request()!r}\n#\n# response:\n" in text
    response = repr(Trigger.Response(success=True, message="MESSAGE"))
    assert "# " + response.split("MESSAGE")[0] + "converged after" in text


def test_documented_parameter_refusal_matches(rcl_context, tmp_path):
    from rclpy.parameter import Parameter

    text = (REPO / "docs" / "parameters.md").read_text(encoding="utf-8")
    with _running_node(rcl_context, tmp_path) as node:
        (result,) = node.set_parameters([Parameter("l2", value=-5.0)])
        assert f"Setting parameter failed: {result.reason}" in text  # what ros2 param set prints
        (result,) = node.set_parameters([Parameter("solve_period", value="fast")])
        assert f"Setting parameter failed: {result.reason}" in " ".join(text.split())
