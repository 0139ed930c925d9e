"""ROS 2 layer: change_node (rclpy), results -> messages (``convert``), stamp
synchroniser (``sync``), node statistics, bag play / record over rclpy (``rosio``).

``change_node`` and ``rosio`` import rclpy; ``convert`` imports the message packages
when called; ``sync`` and ``stats`` work without either. Messages -> ``Frame`` and the
map-bag reader are in ``objcd_ros.pipeline`` (``messages``, ``map_bag``).
"""
