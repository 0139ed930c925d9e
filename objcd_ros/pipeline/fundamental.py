"""The fundamental matrix of a (keyframe, live) pair: from poses + K, else estimated, else none."""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Optional

import numpy as np

from ..geometry import estimate_fundamental, extract_features, fundamental_from_poses, relative_pose
from ..geometry.homography import rotation_homography
from .frame import Frame


class FSource(IntEnum):
    """Where F came from; values match ``objcd_msgs/ObjectChangeArray.SOURCE_*``."""

    NONE = 0
    POSES = 1
    ESTIMATED = 2


@dataclass
class FundamentalChoice:
    """F (3x3, ``x_live^T F x_keyframe = 0``, unit Frobenius norm) or None, and why."""

    F: Optional[np.ndarray]
    source: FSource
    inliers: int = 0
    reason: str = ""


@dataclass
class EstimationSettings:
    enabled: bool = True
    feature: str = "rootsift"
    max_features: int = 2000
    scale: float = 0.5  # docs/geometry.md: 0.5 keeps 0.026 px median error at 0.4x the time
    threshold: float = 1.0


def from_poses(keyframe: Frame, live: Frame) -> Optional[FundamentalChoice]:
    """F from both poses and intrinsics; None when any is missing. A zero baseline
    (pure rotation) has no epipolar constraint: source NONE with that reason."""
    if keyframe.pose is None or live.pose is None or keyframe.K is None or live.K is None:
        return None
    F = fundamental_from_poses(keyframe.K, live.K, relative_pose(keyframe.pose, live.pose))
    if not np.any(F):
        return FundamentalChoice(None, FSource.NONE, 0, "poses have no baseline (same camera centre)")
    return FundamentalChoice(F, FSource.POSES)


def rotation_homography_from_poses(keyframe: Frame, live: Frame, max_baseline: float) -> Optional[np.ndarray]:
    """``geometry.homography.rotation_homography`` of the pair (keyframe pixels -> live
    pixels if the camera only rotated), the model's position prior at small baselines;
    None without both poses and intrinsics or when the baseline exceeds ``max_baseline``."""
    if keyframe.pose is None or live.pose is None or keyframe.K is None or live.K is None:
        return None
    return rotation_homography(keyframe.K, live.K, relative_pose(keyframe.pose, live.pose), max_baseline)


def keyframe_features(image: np.ndarray, s: EstimationSettings) -> Any:
    return extract_features(image, kind=s.feature, max_features=s.max_features, scale=s.scale)


def estimated(keyframe_image: np.ndarray, keyframe_features_: Any, live_image: np.ndarray,
              s: EstimationSettings) -> FundamentalChoice:
    """F estimated from the images (keyframe features reused); source NONE with the reason on failure."""
    if not s.enabled:
        return FundamentalChoice(None, FSource.NONE, 0, "no poses and estimation disabled")
    est = estimate_fundamental(keyframe_image, live_image, features0=keyframe_features_, feature=s.feature,
                               max_features=s.max_features, scale=s.scale, threshold=s.threshold)
    if not est.ok:
        return FundamentalChoice(None, FSource.NONE, est.num_inliers, f"estimation failed: {est.reason}")
    return FundamentalChoice(est.F, FSource.ESTIMATED, est.num_inliers)
