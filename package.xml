<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>soul_ao</name>
  <version>0.1.0</version>
  <description>
    Emulator of SOUL, the adaptive-optics system of the Large Binocular Telescope: a numpy physics
    core (turbulence, pyramid and Shack-Hartmann WFS, RTC, adaptive secondary) and the rclpy nodes
    that run it as a ROS 2 graph.
  </description>
  <maintainer email="soul-ao@example.org">soul_ao maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- launch/loop.launch.py (ros2 launch soul_ao loop.launch.py) only: a ROS 2 distribution brings them; they
       are not on PyPI, so setup.py does not require them and the rest of soul_ao runs without them -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
