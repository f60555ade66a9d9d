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
