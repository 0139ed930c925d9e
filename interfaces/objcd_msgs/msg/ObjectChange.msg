# The change status of one object between a stored map keyframe (t0) and a live
# drive-recorder frame (t1), as decided by OBJ-CDNet / EGMNet.
# No field is ever NaN; "no value" has a documented sentinel instead.

# status values (0 = UNKNOWN, so a default-constructed message says nothing)
uint8 UNKNOWN=0      # not decided
uint8 UNCHANGED=1    # matched in both images, change score <= threshold (see change_probability)
uint8 CHANGED=2      # matched in both images, change score > threshold (e.g. replaced, damaged)
uint8 APPEARED=3     # seen in the live image only (no match in the keyframe)
uint8 DISAPPEARED=4  # seen in the keyframe only, and the live camera could have seen it
uint8 OUT_OF_VIEW=5  # seen in the keyframe only, but (by the camera poses) its viewing ray between the
                     # node's near and far limits lies entirely outside the live image: not a change

# One of the status values above.
uint8 status

# The object in the live image: bbox in live-image pixels, results[0] its class
# and detection score. Empty (no results, zero-size bbox) when the object has no
# live detection (DISAPPEARED, OUT_OF_VIEW).
vision_msgs/Detection2D live

# The object in the keyframe image: bbox in keyframe-image pixels. Empty (no
# results, zero-size bbox) when status is APPEARED.
vision_msgs/Detection2D keyframe

# live_index: index into detections[] of the vision_msgs/Detection2DArray published
# on the node's `detections` topic with the same header stamp as this array.
# keyframe_index: index into detections[] of the Detection2DArray published on
# `keyframe_detections` with that same header stamp (the live image's stamp).
# -1 when the object has no detection on that side.
int32 live_index
int32 keyframe_index

# Stable id of the keyframe object within the map store ("<map_keyframe_id>/<index>",
# the same string as keyframe.id); empty when the object has no keyframe detection.
string map_object_id

# Matching confidence that was compared with the node's gamma, unitless in [0, 1]
# (higher is more confident); 0 when the object is unmatched.
float32 match_confidence

# Change distance d = ||c_live - c_keyframe||^2 of the change network's attended
# features (unitless, squared L2, >= 0). It is the score the node's change threshold is
# compared with only for a model without a calibrated change head (change_score: distance,
# the paper's threshold 0.05); the shipped model compares change_probability instead, and
# d is then for information (the head's input, not a decision).
# NO_DISTANCE (-1) when the object is unmatched (APPEARED, DISAPPEARED, OUT_OF_VIEW).
float32 NO_DISTANCE=-1.0
float32 change_distance

# The change head's probability that the pair changed, unitless in [0, 1]: the score the
# node's change threshold is compared with for a model with a calibrated change head
# (change_score: probability, the shipped model). NO_PROBABILITY (-1) when the object is
# unmatched, or when the model compares the change distance instead (change_score: distance).
float32 NO_PROBABILITY=-1.0
float32 change_probability
