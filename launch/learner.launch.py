"""Launch the feedback IRL learner node.

Usage::

    ros2 launch feedback_irl_ros learner.launch.py
    ros2 launch feedback_irl_ros learner.launch.py namespace:=robot1 mdp:=gridworld:10 \
        store_path:=/var/lib/robot1/feedback.sqlite3 record_path:=/var/log/robot1/bag
    ros2 launch feedback_irl_ros learner.launch.py keyring:=/etc/feedback_irl/keyring.yaml

The node is ``feedback_irl`` (executable ``learner``), configured from
``config/learner.yaml`` (``params_file:=`` to use another file); the
arguments below override that file.  ``store_path`` / ``record_path`` take
``none`` for "off" (``store_path:=default`` is the node's own default store);
``keyring`` is enforced for its sources, and ``require_signed: true`` in a
``params_file`` rejects every unsigned message (docs/signing.md).

This file imports only ``launch``, ``launch_ros`` and the standard library:
``ros2`` from apt runs it with ``/usr/bin/python3``, which sees neither the
package's pip dependencies nor, in a venv workspace, the package.  The
arguments' defaults and descriptions are read from ``config/learner.yaml``, the
file ``scripts/gen_params.py`` writes from the node's parameter table, found
beside this file (``../config``): that is the installed copy when ``ros2
launch`` runs the installed file (plain or ``--symlink-install``: the path is
not resolved, so it stays in the install space), and the source tree's when the
file is run from a checkout, with no ament index needed in either case.
"""

import json
import os
import re

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from launch import LaunchDescription

#: The parameters of the node that are also arguments of this file.
OVERRIDES = ("mdp", "store_path", "record_path", "keyring")

_VALUE_LINE = re.compile(r"    (\w+): (.*)")


def read_learner_yaml(path: str) -> dict:
    """``{name: (default, description)}`` of a generated ``config/learner.yaml``.

    The generator writes each parameter as one line ``    name: value``, whose
    value is a JSON scalar too, under the comment lines of its description;
    this reads that layout, and nothing more general, with the standard library.
    """
    entries, comments = {}, []
    with open(path, encoding="utf-8") as lines:
        for line in lines:
            line = line.rstrip("\n")
            if line.startswith("    # "):
                comments.append(line[len("    # ") :])
                continue
            match = _VALUE_LINE.fullmatch(line)
            if match:
                entries[match.group(1)] = (json.loads(match.group(2)), " ".join(comments))
            comments = []
    return entries


def generate_launch_description() -> LaunchDescription:
    """The learner node with its parameters file and the overriding arguments."""
    # a plain path (not a substitution), so that `ros2 launch ... --show-args` prints it
    default_params = os.path.normpath(
        os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "config", "learner.yaml")
    )
    table = read_learner_yaml(default_params)
    arguments = [
        DeclareLaunchArgument(
            "namespace", default_value="", description="ROS namespace of the learner"
        ),
        DeclareLaunchArgument(
            "params_file",
            default_value=default_params,
            description="YAML parameters file of the learner",
        ),
        *(
            DeclareLaunchArgument(
                name, default_value=str(table[name][0]), description=table[name][1]
            )
            for name in OVERRIDES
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
                name: ParameterValue(LaunchConfiguration(name), value_type=str)
                for name in OVERRIDES
            },
        ],
        output="screen",
        emulate_tty=True,
        sigterm_timeout="15",  # a running solver slice stops within one ADMM iteration
    )
    return LaunchDescription([*arguments, learner])
