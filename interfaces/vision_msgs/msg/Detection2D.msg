# Defines a 2D detection result: class probabilities located in the image.
std_msgs/Header header

# Class probabilities.
ObjectHypothesisWithPose[] results

# 2D bounding box surrounding the object (pixels).
BoundingBox2D bbox

# ID used for consistency across multiple detection messages. May be empty.
string id
