<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fluo_register</name>
  <version>0.1.0</version>
  <description>2D-3D registration: DRR rendering, similarity metrics, bounded two-stage Powell.</description>
  <maintainer email="maintainers@fluo-mocap.invalid">fluo-mocap maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>fluo_common</exec_depend>
  <exec_depend>fluo_calib</exec_depend>
  <exec_depend>fluo_init</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
