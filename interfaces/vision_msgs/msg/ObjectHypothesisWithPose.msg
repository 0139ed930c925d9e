# An object hypothesis that contains pose information.
ObjectHypothesis hypothesis

# The 6D pose of the object hypothesis, in the frame of the containing message's
# header. Unused (all zero) for purely 2D detections.
geometry_msgs/PoseWithCovariance pose
