<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>feedback_irl_ros</name>
  <version>0.1.0</version>
  <description>
    Lifelong reward learning from every kind of operator feedback: MaxEnt IRL on a finite-horizon MDP with
    pairwise preferences, star ratings and oracle values as linear constraints, solved by warm-started ADMM,
    wrapped in an rclpy node that ingests JSON feedback, stores it durably and records MCAP bags.
  </description>
  <maintainer email="maintainers@feedback-irl-ros.invalid">feedback_irl_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-jsonschema</exec_depend>
  <exec_depend>python3-referencing</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- The Python `mcap` library has no rosdep key: `pip install -r requirements.txt` installs it. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
