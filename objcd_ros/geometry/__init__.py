"""Epipolar geometry core (numpy / OpenCV / PoseLib; no rclpy, no torch needed)."""
from .epipolar import (
    box_centers_sizes,
    epipolar_weight,
    normalized_epipolar_distance,
    symmetric_epipolar_distance,
)
from .estimate import ESTIMATORS, FundamentalEstimate, estimate_fundamental
from .features import FEATURE_KINDS, Features, extract_features, match_features, to_gray
from .homography import rotation_homography
from .poses import fundamental_from_poses, relative_pose, skew

__all__ = [
    "ESTIMATORS", "FEATURE_KINDS", "Features", "FundamentalEstimate", "box_centers_sizes",
    "epipolar_weight", "estimate_fundamental", "extract_features", "fundamental_from_poses",
    "match_features", "normalized_epipolar_distance", "relative_pose", "rotation_homography", "skew",
    "symmetric_epipolar_distance", "to_gray",
]
