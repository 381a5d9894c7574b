cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

# Stand-in for ROS 2's tf2_msgs providing only TFMessage (see ../README.md); built by scripts/setup.sh only
# when no tf2_msgs is installed in the underlay.
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
