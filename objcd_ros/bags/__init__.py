"""rosbag2 bags without rclpy: ``reader`` (``BagReader``, damage-tolerant MCAP / sqlite3
reading that names what it lost) and ``typestore`` (``typestore()``: the rosbags Jazzy
typestore with vision_msgs and objcd_msgs registered)."""
