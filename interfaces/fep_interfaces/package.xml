<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fep_interfaces</name>
  <version>0.1.0</version>
  <description>
    The ROS 2 interfaces of fep_language_robot: the PlanSentence action of planner_node (plan a
    joint trajectory for a goal sentence, with feedback per planning iteration and cancel).
  </description>
  <maintainer email="maintainers@fep-language-robot.org">fep_language_robot maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>action_msgs</depend>
  <depend>trajectory_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
