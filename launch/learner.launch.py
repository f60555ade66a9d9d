"""Launch the feedback IRL learner node.

Usage::

    ros2 launch feedback_irl_ros learner.launch.py
    ros2 launch feedback_irl_ros learner.launch.py namespace:=robot1 mdp:=gridworld:10 \
        store_path:=/var/lib/robot1/feedback.sqlite3 record_path:=/var/log/robot1/bag

The node is ``feedback_irl`` (executable ``learner``), configured from
``config/learner.yaml`` (``params_file:=`` to use another file); the
arguments below override that file.  ``store_path`` / ``record_path`` take
``none`` for "off" (``store_path:=default`` is the XDG default location).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from feedback_irl_ros.learner.parameters import PARAMETERS
from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    """The learner node with its parameters file and the overriding arguments."""
    # a plain path (not a substitution), so that `ros2 launch ... --show-args` prints it
    default_params = os.path.join(
        get_package_share_directory("feedback_irl_ros"), "config", "learner.yaml"
    )
    arguments = [
        DeclareLaunchArgument(
            "namespace", default_value="", description="ROS namespace of the learner"
        ),
        DeclareLaunchArgument(
            "params_file",
            default_value=default_params,
            description="YAML parameters file of the learner",
        ),
        # defaults and descriptions from the node's parameter table
        DeclareLaunchArgument(
            "mdp",
            default_value=str(PARAMETERS["mdp"].default),
            description=PARAMETERS["mdp"].description,
        ),
        DeclareLaunchArgument(
            "store_path",
            default_value=str(PARAMETERS["store_path"].default),
            description=PARAMETERS["store_path"].description,
        ),
        DeclareLaunchArgument(
            "record_path",
            default_value="none",
            description="rosbag2 directory to record into, or 'none'",
        ),
    ]
    learner = Node(
        package="feedback_irl_ros",
        executable="learner",
        name="feedback_irl",
        namespace=LaunchConfiguration("namespace"),
        parameters=[
            LaunchConfiguration("params_file"),
            {
                "mdp": ParameterValue(LaunchConfiguration("mdp"), value_type=str),
                "store_path": ParameterValue(LaunchConfiguration("store_path"), value_type=str),
                "record_path": ParameterValue(LaunchConfiguration("record_path"), value_type=str),
            },
        ],
        output="screen",
        emulate_tty=True,
        sigterm_timeout="15",  # a running solver slice stops within one ADMM iteration
    )
    return LaunchDescription([*arguments, learner])
