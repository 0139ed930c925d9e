# One landmark (physical object) of the object map as the change node's map session
# sees it after one live frame (docs/map.md, docs/node.md "The node on the map").
# Only landmarks this frame gave evidence for are published (see frame_evidence).
# No field is ever NaN; "no value" has a documented sentinel instead.

# Status values: the map's decision over the evidence of every drive in the store plus
# this node's activation so far (objcd_ros.mapping.evidence.decide, the same rules as
# `objcd map update`). The numbers of UNCHANGED..DISAPPEARED are those of ObjectChange.
uint8 UNOBSERVED=0   # not decided: too few expected views, or tentative (no position)
uint8 UNCHANGED=1    # mostly seen, same category, the change net does not call it changed
uint8 CHANGED=2      # mostly seen as another category or above the change threshold
uint8 APPEARED=3     # a drive-born object where the survey should have seen it
uint8 DISAPPEARED=4  # mostly missed where the camera should have seen it
uint8 status

# Stable id of the landmark in the map store (the decimal landmark id, the `id` of
# `objcd map export`).
string id

# Category (class name) of the landmark (the majority of its survey detections).
string category

# Position of the landmark in the map frame (the `map_markers` frame id), metres.
# All zero when tentative is true (the landmark has no triangulated position).
geometry_msgs/Point position
bool tentative

# 1-sigma position uncertainty of the landmark's largest axis, metres (>= 0).
# NO_SIGMA (-1) when tentative.
float32 NO_SIGMA=-1.0
float32 sigma_m

# Metric size of the landmark (median box extent at its depth): width and height, metres.
float32 width_m
float32 height_m

# Confidence of status, unitless in [0, 1]: the share of the expected views that support
# it times min(1, views / full_confidence_views); 0 for UNOBSERVED.
float32 confidence

# Evidence summed over every drive in the store plus this activation so far, views:
# same (associated, same category, change score at most the threshold), changed
# (associated, another category or above it), missed (visible, no detection),
# appeared (live views of a drive-born object).
uint32 evidence_same
uint32 evidence_changed
uint32 evidence_missed
uint32 evidence_appeared

# What this frame said about the landmark.
uint8 FRAME_SAME=1     # associated with live detection live_index, same
uint8 FRAME_CHANGED=2  # associated with live detection live_index, changed
uint8 FRAME_MISSED=3   # visible and placed well enough, no live detection associated
uint8 frame_evidence

# Index into detections[] of the vision_msgs/Detection2DArray published on the node's
# `detections` topic with the same header stamp; -1 when frame_evidence is FRAME_MISSED.
int32 live_index

# The change score of the associated pair that the node's change threshold was compared
# with (unitless, >= 0; the change head's probability for the shipped model).
# NO_SCORE (-1) when missed, or when no change score was computed (another category, or
# the landmark has no box in the compared keyframe).
float32 NO_SCORE=-1.0
float32 change_score
