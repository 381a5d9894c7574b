<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.1.0</version>
  <description>Stand-in for ROS 2's tf2_msgs that provides only the TFMessage message (the type of /tf and
    /tf_static), with the upstream definition, for toolchains without ros-jazzy-tf2-msgs (the PyPI ROS 2
    Jazzy wheels). A full ROS 2 install's own tf2_msgs takes precedence: uav-ipp's setup builds this only
    when no tf2_msgs is installed.</description>
  <maintainer email="maintainers@uav-ipp.dev">uav-ipp maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
