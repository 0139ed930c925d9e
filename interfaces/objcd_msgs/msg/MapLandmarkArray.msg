# The object map's landmarks that one live frame gave evidence for (change node,
# parameter map_db; topic `map_changes`). No field is ever NaN.

# Header copied from the live image (stamp and frame_id of the live camera), the same
# header as the node's `changes` and `detections` of this frame.
std_msgs/Header header

# Frame id of every landmark position (the map frame; the frame of `map_markers`).
string map_frame_id

# The live drive this node's activation is in the map store: "live:<node>:<activation
# start, UTC>:<random>" (the store's drives.fingerprint when map_db_write is true).
string drive_id

# Counts of this frame: landmarks the node holds (loaded at configure near its
# keyframes), landmarks the camera could see (visibility), landmarks a live detection
# was associated with.
uint32 landmarks_held
uint32 landmarks_visible
uint32 landmarks_associated

# One entry per landmark with evidence from this frame, by landmark id.
MapLandmark[] landmarks
