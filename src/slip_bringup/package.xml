<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>slip_bringup</name>
  <version>0.1.0</version>
  <description>Launch files, parameter YAML and the recorder/replay nodes of slip-stack.</description>
  <maintainer email="maintainers@slip-stack.org">slip-stack maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>slip_msgs</exec_depend>
  <exec_depend>slip_core</exec_depend>
  <exec_depend>slip_sim_node</exec_depend>
  <exec_depend>slip_controller_node</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
