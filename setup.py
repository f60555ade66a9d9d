"""Build script: ament_python layout (works with colcon and with plain pip)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "feedback_irl_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "benchmarks"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/msg_schemas", glob("msg_schemas/*.json")),
    ],
    python_requires=">=3.10",
    # ROS 2 Jazzy itself (rclpy, std_msgs, ...) is not listed: it comes from apt in a ROS
    # workspace, or from requirements-ros.txt (PyPI wheels) in a plain virtual environment.
    install_requires=[
        "numpy>=1.24",
        "scipy>=1.11",
        "jsonschema>=4.18",
        "referencing",
        "pyyaml",
        "mcap>=1.1",
        "rosbags>=0.11",
        "threadpoolctl>=3",
        # Ed25519 station keys (feedback_irl_ros/io/signing.py); 41 is Ubuntu 24.04's python3-cryptography
        "cryptography>=41",
    ],
    extras_require={
        "plots": ["matplotlib>=3.6"],
        "test": [
            "pytest>=7",
            "pytest-timeout",
            "pytest-xdist>=3.5",
            "mcap-ros2-support>=0.5",
            "matplotlib>=3.6",
        ],
    },
    zip_safe=True,
    maintainer="feedback_irl_ros maintainers",
    maintainer_email="maintainers@feedback-irl-ros.invalid",
    description="Reward learning from demonstrations, preferences, star ratings and oracle values (ROS 2).",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            # signals owned before the node's imports (feedback_irl_ros/nodes/executables.py)
            "learner = feedback_irl_ros.nodes.executables:learner",
            "operator_sim = feedback_irl_ros.nodes.executables:operator_sim",
            "feedback_irl = feedback_irl_ros.__main__:main",
        ],
    },
)
