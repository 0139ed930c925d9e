# Defines a 3D detection result.
std_msgs/Header header

# Class probabilities. Does not have to include hypotheses for all possible object ids.
ObjectHypothesisWithPose[] results

# 3D bounding box surrounding the object.
BoundingBox3D bbox

# ID used for consistency across multiple detection messages. May be empty.
string id
