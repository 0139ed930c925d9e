# Provides meta-information about a visual pipeline: the class map and the
# detection threshold. Published once, transient local.
std_msgs/Header header

# An array of uint16 keys and string values containing the association
# between class identifiers and their names.
VisionClass[] class_map

# The value between 0-1 used as confidence threshold for the inference.
float32 threshold
