"""Launch the learner and a simulated operator station together (the interactive demo).

Usage::

    ros2 launch feedback_irl_ros demo.launch.py
    ros2 launch feedback_irl_ros demo.launch.py namespace:=robot1 seed:=3 contradiction_fraction:=0.1 \
        record_path:=/tmp/feedback_demo_bag

Watch the learning with ``ros2 topic echo --full-length /operator_sim/evaluation``
(the misprediction error of the learner's policy) and ``ros2 topic echo
--full-length /learner_status`` (without ``--full-length``, ``ros2 topic echo``
cuts strings after 128 characters); with ``namespace:=robot1`` both nodes and
their topics move under ``/robot1``.  Unlike ``python -m feedback_irl_ros demo``
(which runs for a fixed time on a private domain and writes plots), this runs
until Ctrl-C on the current ``ROS_DOMAIN_ID``.  By default nothing is stored
(``store_path:=none``), so every run starts from scratch.
"""

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    """Learner + operator simulator on the same MDP."""
    share = FindPackageShare("feedback_irl_ros")
    mdp = LaunchConfiguration("mdp")
    namespace = LaunchConfiguration("namespace")
    arguments = [
        DeclareLaunchArgument(
            "namespace", default_value="", description="ROS namespace of both nodes"
        ),
        DeclareLaunchArgument(
            "mdp", default_value="gridworld:8", description="world model of both nodes"
        ),
        DeclareLaunchArgument(
            "seed", default_value="0", description="seed of the operator's hidden reward"
        ),
        DeclareLaunchArgument(
            "contradiction_fraction",
            default_value="0.05",
            description="fraction of deliberately wrong operator answers",
        ),
        DeclareLaunchArgument(
            "store_path", default_value="none", description="learner feedback store"
        ),
        DeclareLaunchArgument(
            "record_path", default_value="none", description="learner rosbag2 recording"
        ),
    ]
    learner = Node(
        package="feedback_irl_ros",
        executable="learner",
        name="feedback_irl",
        namespace=namespace,
        parameters=[
            PathJoinSubstitution([share, "config", "learner.yaml"]),
            {
                "mdp": ParameterValue(mdp, value_type=str),
                "store_path": ParameterValue(LaunchConfiguration("store_path"), value_type=str),
                "record_path": ParameterValue(LaunchConfiguration("record_path"), value_type=str),
            },
        ],
        output="screen",
        emulate_tty=True,
        sigterm_timeout="15",
    )
    operator = Node(
        package="feedback_irl_ros",
        executable="operator_sim",
        name="operator_sim",
        namespace=namespace,
        parameters=[
            PathJoinSubstitution([share, "config", "operator_sim.yaml"]),
            {
                "mdp": ParameterValue(mdp, value_type=str),
                "seed": ParameterValue(LaunchConfiguration("seed"), value_type=int),
                "contradiction_fraction": ParameterValue(
                    LaunchConfiguration("contradiction_fraction"), value_type=float
                ),
            },
        ],
        output="screen",
        emulate_tty=True,
    )
    return LaunchDescription([*arguments, learner, operator])
