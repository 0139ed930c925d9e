"""ROS 2 layer: change_node (rclpy), message conversion, stamp synchroniser, map-bag reader.

Only ``change_node`` imports rclpy; ``convert`` (input side), ``sync``, ``stats`` and
``map_bag`` work without it (offline replay uses them).
"""
