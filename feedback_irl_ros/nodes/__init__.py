"""The ROS 2 nodes: the only modules that import rclpy and ROS message packages.

Each node module is imported only by its entry point (``ros2 run``, ``python -m``
or a subcommand of ``python -m feedback_irl_ros``).
"""
