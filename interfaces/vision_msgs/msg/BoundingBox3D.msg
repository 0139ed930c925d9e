# A 3D bounding box that can be positioned and rotated about its center (6 DOF).
# Dimensions are in meters.

# The 3D position and orientation of the bounding box center.
geometry_msgs/Pose center

# The total size of the bounding box, in meters, surrounding the object's center pose.
geometry_msgs/Vector3 size
