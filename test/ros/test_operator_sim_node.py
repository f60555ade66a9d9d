"""The operator-sim node built in a private rclpy context from config/operator_sim.yaml."""

from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]


def test_operator_params_file_loads(tmp_path):
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from feedback_irl_ros.nodes.operator_sim_node import OperatorSimNode

    ctx = Context()
    rclpy.init(
        context=ctx,
        args=[
            "x",
            "--ros-args",
            "--params-file",
            str(REPO / "config" / "operator_sim.yaml"),
            "-p",
            "mdp:=gridworld:3",
        ],
        signal_handler_options=SignalHandlerOptions.NO,
    )
    try:
        node = OperatorSimNode(context=ctx)
        try:
            assert node.get_parameter("preference_rate").value == 5.0
            assert node.mdp.n_states == 9
            from rclpy.parameter import Parameter

            (res,) = node.set_parameters([Parameter("preference_rate", value=-1.0)])
            assert not res.successful
            (res,) = node.set_parameters([Parameter("preference_rate", value=7)])
            assert res.successful and node._rates.preference == 7.0
        finally:
            node.destroy_node()
    finally:
        ctx.try_shutdown()


def _sim_node(tmp_path, *params: str):
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from feedback_irl_ros.nodes.operator_sim_node import OperatorSimNode

    ctx = Context()
    args = ["x", "--ros-args", "-p", "mdp:=gridworld:3"]
    for p in params:
        args += ["-p", p]
    rclpy.init(context=ctx, args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        return ctx, OperatorSimNode(context=ctx)
    except BaseException:
        ctx.try_shutdown()
        raise


def test_operator_signs_with_its_signing_key(tmp_path):
    from feedback_irl_ros.io.messages import parse_message
    from feedback_irl_ros.io.signing import Keyring, SignaturePolicy, keygen

    key_path, ring_path = keygen("station_a", tmp_path)
    ctx, node = _sim_node(tmp_path, f"signing_key:={key_path}")
    try:
        assert node.generator.source == "station_a"  # source '' = the key's station
        policy = SignaturePolicy(Keyring.load(ring_path), require_signed=True)
        for kind in ("demonstration", "preference", "star_rating", "oracle"):
            (text,) = node.generator.make(kind, 1)
            assert policy.check(kind, parse_message(kind, text, node.mdp)) == "verified"
    finally:
        node.destroy_node()
        ctx.try_shutdown()


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["source:=station_b"], "invalid parameter source: 'station_b', but signing_key is"),
        (
            ["signing_key:={dir}/absent.key"],
            "invalid parameter signing_key: .*cannot read the key",
        ),
    ],
)
def test_operator_refuses_a_key_it_cannot_use(tmp_path, extra, match):
    from feedback_irl_ros.io.signing import keygen
    from feedback_irl_ros.learner.startup import StartupError

    key_path, _ = keygen("station_a", tmp_path)
    params = [f"signing_key:={key_path}"] + [e.format(dir=tmp_path) for e in extra]
    with pytest.raises(StartupError, match=match):
        _sim_node(tmp_path, *params)
