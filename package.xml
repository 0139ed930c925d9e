<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>objcd_ros</name>
  <version>0.1.0</version>
  <description>
    Object-level scene change detection between a live drive-recorder frame and a
    stored map keyframe seen from another viewpoint: OBJ-CDNet with the
    epipolar-guided deep graph matching network EGMNet (Doi et al.).
  </description>
  <maintainer email="dev@objcd-ros.invalid">objcd_ros developers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <!-- ROS packages the nodes use. No RMW is named: the middleware is the user's choice. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>vision_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>  <!-- map_markers (parameter map_db) -->
  <exec_depend>objcd_msgs</exec_depend>
  <exec_depend>launch_ros</exec_depend>  <!-- launch/change_node.launch.py only -->

  <!-- Python packages with rosdep keys. The others (torch, torchvision, poselib,
       safetensors, rosbags, lz4 and zstandard for MCAP chunks, ray for `objcd fleet`,
       psycopg for a postgresql:// map store; for tests mcap, mcap-ros2-support, pygmtools) have no
       rosdep key and come from requirements.txt / requirements-test.txt with pip,
       see docs/setup.md "Inside a ROS 2 Jazzy colcon workspace". -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- the DDS tests run over Fast DDS (Jazzy's default RMW) -->
  <test_depend>rmw_fastrtps_cpp</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
