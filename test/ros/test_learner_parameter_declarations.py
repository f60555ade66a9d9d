"""The learner node declares every parameter of the one table, with its descriptor (rclpy, no DDS traffic)."""

from __future__ import annotations

import pytest

from feedback_irl_ros.learner.parameters import LEARNER_PARAMETERS

pytestmark = pytest.mark.timeout(60)


def test_node_declares_the_table():
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from feedback_irl_ros.nodes.learner_node import LearnerNode

    ROS_TYPE = {
        "string": Parameter.Type.STRING,
        "double": Parameter.Type.DOUBLE,
        "integer": Parameter.Type.INTEGER,
        "bool": Parameter.Type.BOOL,
    }

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        overrides = [
            Parameter("store_path", value="none"),
            Parameter("solver_process", value=False),
        ]
        node = LearnerNode(context=ctx, parameter_overrides=overrides, namespace="/table")
        try:
            names = [spec.name for spec in LEARNER_PARAMETERS]
            descriptors = dict(zip(names, node.describe_parameters(names)))
            for spec in LEARNER_PARAMETERS:
                d = descriptors[spec.name]
                assert d.description == spec.description
                assert d.read_only == spec.read_only
                assert d.additional_constraints == spec.constraint_text
                if spec.type == "double" and spec.ranged:
                    (r,) = d.floating_point_range
                    assert (r.from_value, r.to_value) == spec.descriptor_bounds
                # typed as declared, so that a double never becomes an integer
                assert not d.dynamic_typing
                assert d.type == ROS_TYPE[spec.type].value, spec.name
                if spec.type == "integer" and spec.ranged:
                    (r,) = d.integer_range
                    assert (r.from_value, r.to_value) == (spec.low, spec.high)
                if spec.name not in ("store_path", "solver_process"):
                    assert node.get_parameter(spec.name).value == spec.default, spec.name
        finally:
            node.close()
            node.destroy_node()
    finally:
        ctx.try_shutdown()
