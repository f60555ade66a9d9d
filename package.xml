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
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-cryptography</exec_depend>
  <!-- From pip, not rosdep (requirements.txt, see the README's workspace section): mcap, rosbags,
       referencing and threadpoolctl have no rosdep key, and Ubuntu 24.04's python3-jsonschema (4.10.3)
       predates the `referencing` API (jsonschema >= 4.18) that the message validation uses. Every key above is checked
       against rosdistro Jazzy by test/ros/test_package_xml.py. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
