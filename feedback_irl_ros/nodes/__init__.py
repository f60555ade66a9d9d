"""The ROS 2 floor: the only modules that import rclpy or ROS message packages.

:mod:`.learner_node` (``class LearnerNode(Node)``, the ``learner`` executable),
:mod:`.operator_sim_node` (``class OperatorSimNode(Node)``, the ``operator_sim`` executable),
:mod:`.run` (the shared ``main``: arguments, signals, spin, ordered teardown),
:mod:`.ros_conversions` (arrays and reports to ROS messages, QoS profiles),
:mod:`.replay` (play a bag's feedback into a learner) and :mod:`.demo` (learner
plus operator simulator on a private domain).  Each node module is imported only by
its entry point (``ros2 run``, ``python -m`` or a subcommand of ``python -m
feedback_irl_ros``); nothing is imported here, so that ``import
feedback_irl_ros.nodes.run`` does not load the learner.
"""
