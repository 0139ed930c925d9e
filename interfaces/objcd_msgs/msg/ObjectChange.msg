# The change status of one object between a stored map keyframe (t0) and a live
# drive-recorder frame (t1), as decided by OBJ-CDNet / EGMNet.

# status values
uint8 UNCHANGED=0    # matched in both images, change distance <= threshold
uint8 CHANGED=1      # matched in both images, change distance > threshold (e.g. replaced, damaged)
uint8 APPEARED=2     # seen in the live image only (no match in the keyframe)
uint8 DISAPPEARED=3  # seen in the keyframe only (no match in the live image)

# One of the status values above.
uint8 status

# The object in the live image: bbox in live-image pixels, results[0] its class
# and detection score. Empty (no results, zero-size bbox) when status is DISAPPEARED.
vision_msgs/Detection2D live

# The object in the keyframe image: bbox in keyframe-image pixels. Empty (no
# results, zero-size bbox) when status is APPEARED.
vision_msgs/Detection2D keyframe

# Index of this object in the published live / keyframe Detection2DArray of the
# same stamp; -1 when the object has no detection on that side.
int32 live_index
int32 keyframe_index

# Matching confidence S_ij of the graph matcher, unitless in [0, 1] (higher is
# more confident); 0 when the object is unmatched.
float32 match_confidence

# Change distance d = ||c_live - c_keyframe||^2 of the change network's attended
# features (unitless, squared L2); an object pair is CHANGED when d exceeds the
# node's change threshold (the paper's 0.05). NaN when the object is unmatched.
float32 change_distance
