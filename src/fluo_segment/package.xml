<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fluo_segment</name>
  <version>0.1.0</version>
  <description>Femur segmentation with nnU-Net v2: dataset export, training, inference node, classical baseline.</description>
  <maintainer email="maintainers@fluo-mocap.invalid">fluo-mocap maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>fluo_common</exec_depend>
  <exec_depend>fluo_calib</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
