"""The rclpy internals the nodes use (:mod:`feedback_irl_ros.nodes.rclpy_private`) are still there.

Each function there degrades quietly when its internal is missing, so that a node keeps running on
another rclpy; these tests are where such a change shows, loudly, with the name of what changed.
"""

from __future__ import annotations

import concurrent.futures
import time

from feedback_irl_ros.nodes.rclpy_private import (
    executor_thread_pool,
    parameter_overrides,
    take_queued,
)


def test_node_keeps_the_start_values_in_parameter_overrides(rcl_context):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    node = Node(
        "overrides",
        context=rcl_context,
        parameter_overrides=[Parameter("solve_period", value=2.5), Parameter("typo", value=1)],
    )
    try:
        assert hasattr(node, "_parameter_overrides"), (
            "rclpy.node.Node._parameter_overrides is gone"
        )
        assert parameter_overrides(node) == {"solve_period": 2.5, "typo": 1}
    finally:
        node.destroy_node()


def test_a_subscription_handle_takes_queued_messages(rcl_context):
    from rclpy.node import Node
    from std_msgs.msg import String

    node = Node("take", context=rcl_context)
    try:
        sub = node.create_subscription(String, "take_test", lambda _m: None, 10, raw=True)
        pub = node.create_publisher(String, "take_test", 10)
        assert callable(getattr(sub.handle, "take_message", None)), (
            "rclpy Subscription.handle.take_message is gone"
        )
        for i in range(3):
            pub.publish(String(data=f"m{i}"))
        taken: list = []
        deadline = time.monotonic() + 10
        while len(taken) < 3 and time.monotonic() < deadline:
            taken += take_queued(sub, 10)
            time.sleep(0.01)
        assert len(taken) == 3, "take_queued took nothing from a subscription with 3 messages"
        message, info = taken[0]
        assert isinstance(message, bytes) and b"m0" in message
        assert "received_timestamp" in info
        assert take_queued(sub, 10) == []
    finally:
        node.destroy_node()


def test_the_multithreaded_executor_has_a_thread_pool(rcl_context):
    from rclpy.executors import MultiThreadedExecutor

    executor = MultiThreadedExecutor(context=rcl_context)
    try:
        pool = executor_thread_pool(executor)
        assert isinstance(pool, concurrent.futures.ThreadPoolExecutor), (
            "rclpy MultiThreadedExecutor._executor is no longer its ThreadPoolExecutor"
        )
    finally:
        executor.shutdown()
