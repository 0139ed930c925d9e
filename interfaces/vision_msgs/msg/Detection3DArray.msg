# A list of 3D detections, for a multi-object 3D detector.
std_msgs/Header header

# A list of the detected proposals.
Detection3D[] detections
