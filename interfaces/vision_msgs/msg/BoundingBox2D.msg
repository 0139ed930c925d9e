# A 2D bounding box that can be rotated about its center.
# All dimensions are in pixels, as floating point for sub-pixel precision.

# The 2D position (pixels) and orientation (radians) of the box center.
vision_msgs/Pose2D center

# The total size (pixels) of the box relative to the pose of its center.
float64 size_x
float64 size_y
