# All object changes found between one live frame and the map keyframe it was
# associated with.

# Header copied from the live image (stamp and frame_id of the live camera).
std_msgs/Header header

# Identifier of the map keyframe (its frame_id, or a map-provided id) and the
# stamp of the keyframe image.
string keyframe_id
builtin_interfaces/Time keyframe_stamp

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

# One entry per live object and per unmatched keyframe object.
ObjectChange[] changes
