<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vfd_msgs</name>
  <version>0.1.0</version>
  <description>vfd-hal's own messages (GLR samples, discontinuity lines, detection events,
    laser state and command, lockstep ticks): the layouts of the vfd-hal bus, generated
    from vfd_hal/codec.py MSG_DEFINITIONS.</description>
  <maintainer email="vfd-hal@localhost">vfd-hal</maintainer>
  <license>MIT</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
