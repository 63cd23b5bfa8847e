cmake_minimum_required(VERSION 3.8)
project(fep_interfaces)

# The interfaces of fep_language_robot (an ament_python package cannot generate them itself).
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(trajectory_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "action/PlanSentence.action"
  DEPENDENCIES trajectory_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
