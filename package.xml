<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>icdc_ros</name>
  <version>0.1.0</version>
  <description>iCDC (Implicit Cross-Domain Correspondences): per-domain NeRFs generate dense cross-season
    correspondences that train long-term invariant local features (R2D2, SiLK); bag replay, depth rendering,
    correspondence generation, extractor training and localization as ROS 2 nodes.</description>
  <maintainer email="icdc-ros@example.org">icdc_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- launch/*.launch.py (ros2 launch icdc_ros ...) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-h5py</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- Not in rosdep's default keys: installed with pip from requirements.txt (torch==2.13.0,
       pycolmap, pyceres (the map BA's pose priors), poselib, rosbags, mcap, mcap-ros2-support,
       safetensors, numba: optional, the correspondence core falls back to torch without it). -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
