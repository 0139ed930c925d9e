"""Bag replay (no rclpy in the offline parts): a damage-tolerant rosbag2 reader, offline
replay through the change pipeline, the change report with temporal voting, and the
rclpy bag player / recorder used to feed and watch a live change_node."""
