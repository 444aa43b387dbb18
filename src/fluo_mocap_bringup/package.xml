<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fluo_mocap_bringup</name>
  <version>0.1.0</version>
  <description>Session readers (C3D, DICOM, volumes), phantom generator, replay, sync, MCAP recorder and player, graph runner, the fluo command.</description>
  <maintainer email="maintainers@fluo-mocap.invalid">fluo-mocap maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>fluo_common</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
