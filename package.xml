<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fep_language_robot</name>
  <version>0.1.0</version>
  <description>
    Language-grounded robot planning by active inference: a predictive-coding model of vision,
    proprioception and language (PV-RNN with parametric bias) that plans joint trajectories from
    goal sentences and describes observed behaviour, with a PyBullet arm simulator, a scripted
    demonstrator and rosbag2 datasets.
  </description>
  <maintainer email="maintainers@fep-language-robot.org">fep_language_robot maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- The planner's action (interfaces/fep_interfaces, in this repository). -->
  <depend>fep_interfaces</depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- Python dependencies by rosdep key; torch, pybullet, rosbags and mcap-ros2-support have no
       rosdep key: install them with pip (see README). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-mcap</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-flake8</test_depend>
  <test_depend>python3-pydocstyle</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
