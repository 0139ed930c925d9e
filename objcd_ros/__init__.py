"""objcd_ros: object-level scene change detection (OBJ-CDNet / EGMNet) for ROS 2.

The core (``geometry``, ``model``, ``data``, ``pipeline``) imports no rclpy; the
ROS node and the bag replay are thin layers over it.
"""

__version__ = "0.1.0"
