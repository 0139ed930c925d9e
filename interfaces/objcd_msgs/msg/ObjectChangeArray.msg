# All object changes found between one live frame and the map keyframe it was
# associated with. No field is ever NaN.

# Header copied from the live image (stamp and frame_id of the live camera). The
# node's detections, keyframe_detections, change_mask, keyframe_change_mask and
# debug_image of this frame carry the same header.
std_msgs/Header header

# Header of the map keyframe image (its stamp and camera frame_id) and its stable
# id in the map store (default "<frame_id>@<sec>.<nanosec>" of that stamp).
std_msgs/Header keyframe_header
string map_keyframe_id

# Where the fundamental matrix came from.
uint8 SOURCE_NONE=0       # no geometry: matching ran without the epipolar term
uint8 SOURCE_POSES=1      # from the two camera poses and intrinsics
uint8 SOURCE_ESTIMATED=2  # estimated from feature matches between the two images
uint8 fundamental_source

# Fundamental matrix, row-major 3x3, unitless (defined up to scale, stored with
# unit Frobenius norm), such that x_live^T F x_keyframe = 0 for homogeneous pixel
# coordinates x = (u, v, 1) of the same point in the live and keyframe images.
# All zeros when fundamental_source is SOURCE_NONE.
float64[9] fundamental_matrix

# Number of feature correspondences consistent with F (SOURCE_ESTIMATED only; 0 otherwise).
uint32 inlier_count

# One entry per live object (in the order of the live detections), then one per
# unmatched keyframe object.
ObjectChange[] changes
