cmake_minimum_required(VERSION 3.8)
project(objcd_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(vision_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ObjectChange.msg"
  "msg/ObjectChangeArray.msg"
  "msg/MapLandmark.msg"
  "msg/MapLandmarkArray.msg"
  DEPENDENCIES std_msgs builtin_interfaces geometry_msgs vision_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
