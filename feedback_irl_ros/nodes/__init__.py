"""The ROS 2 floor: the only modules that import rclpy or ROS message packages.

:mod:`.learner_node` (``class LearnerNode(Node)``, the ``learner`` executable),
:mod:`.run` (the shared ``main``: arguments, signals, spin, ordered teardown),
:mod:`.ros_conversions` (arrays and reports to ROS messages, QoS profiles),
:mod:`.replay` (play a bag's feedback into a learner) and :mod:`.demo` (learner
plus operator simulator on a private domain).  Nothing is imported here, so that
``import feedback_irl_ros.nodes.run`` does not load the learner.
"""
