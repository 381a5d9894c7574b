<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>uav_ipp_train</name>
  <version>0.1.0</version>
  <description>The teacher: multi-agent environment, centralized critic, COMA learner, ADR fitting,
    evaluation and plots; the collector and trainer nodes and the command-line tools.</description>
  <maintainer email="maintainers@uav-ipp.dev">uav-ipp maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>uav_ipp_msgs</exec_depend>
  <exec_depend>uav_ipp_agent</exec_depend>
  <exec_depend>uav_ipp_sim</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-torch</exec_depend>

  <exec_depend>python3-sklearn</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-tensorboard-pip</exec_depend>
  <exec_depend>python3-gymnasium-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-opencv</exec_depend>

  <!-- pip-only: Python libraries with no rosdep key (pip, pinned in requirements/python.txt):
       pettingzoo
       mcap
       ray
       threadpoolctl
  -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
