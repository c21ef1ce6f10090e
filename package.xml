<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hcrl_ros</name>
  <version>0.1.0</version>
  <description>Communicating hierarchical neural controllers for zero-shot task generalization (Oh et al.): the
    instruction grid world, subtask and meta controllers, and ROS 2 nodes that run them over topics.</description>
  <maintainer email="maintainers@hcrl-ros.dev">hcrl_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS packages the nodes import or whose interfaces they use (test/test_ament.py checks the imports) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>hcrl_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>unique_identifier_msgs</exec_depend>
  <!-- torch, mcap, gymnasium and the rest come from requirements.lock (pip), not from rosdep -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
