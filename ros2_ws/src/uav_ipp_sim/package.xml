<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>uav_ipp_sim</name>
  <version>0.1.0</version>
  <description>The simulated world: terrain scenarios and ground truth, noisy camera simulation,
    lattice motion of the UAVs, the radio range model; the sim node and the comms relay.</description>
  <maintainer email="maintainers@uav-ipp.dev">uav-ipp maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>uav_ipp_msgs</exec_depend>
  <exec_depend>uav_ipp_agent</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>

  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-scipy</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-torch</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
