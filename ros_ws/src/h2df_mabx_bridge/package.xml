<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>h2df_mabx_bridge</name>
  <version>0.1.0</version>
  <description>The MABX UDP protocol codec, the bridge node and the virtual MABX.</description>
  <maintainer email="h2df@example.org">h2df developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>h2df_msgs</exec_depend>
  <exec_depend>h2df_common</exec_depend>
  <exec_depend>h2df_plant</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
