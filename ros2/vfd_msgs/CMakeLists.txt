# Generated from vfd_hal/codec.py MSG_DEFINITIONS
# (python -m vfd_hal.bridge.msgs ros2/).
cmake_minimum_required(VERSION 3.8)
project(vfd_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ClockTick.msg"
  "msg/DetectionEvent.msg"
  "msg/GlrSample.msg"
  "msg/LaserCommand.msg"
  "msg/LaserState.msg"
  "msg/LineObservation.msg"
  "msg/RunEvent.msg"
  DEPENDENCIES geometry_msgs std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
