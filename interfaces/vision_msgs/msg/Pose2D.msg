# A 2D pose: position and a rotation in radians, positive counter-clockwise.
vision_msgs/Point2D position
float64 theta
