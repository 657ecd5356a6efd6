<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>slip_controller_node</name>
  <version>0.1.0</version>
  <description>ROS 2 controller node of the SLIP hopper: answers each apex state with a touchdown command within its deadline (DLQR, NLQR on surrogates or the exact map, deadbeat).</description>
  <maintainer email="maintainers@slip-stack.org">slip-stack maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>slip_msgs</exec_depend>
  <exec_depend>slip_core</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
