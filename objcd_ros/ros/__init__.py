"""ROS 2 layer (rclpy): the change node, message conversions, keyframe store."""
