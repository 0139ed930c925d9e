"""The rotation homography of a camera pair: the one implementation that training,
evaluation and the node's pipeline all use (the model's optional position prior)."""
from __future__ import annotations

from typing import Optional

import numpy as np


def rotation_homography(K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray,
                        max_baseline: float = float("inf")) -> Optional[np.ndarray]:
    """``H = K1 R K0^-1`` (3x3 float64): camera-0 (keyframe) pixels -> camera-1 (live)
    pixels if the camera only rotated, with ``R = T_0to1[:3, :3]`` (``T_0to1`` as in
    ``fundamental_from_poses``); None when the baseline ``|t|`` exceeds ``max_baseline``
    metres (or is not finite)."""
    T = np.asarray(T_0to1, np.float64)
    if not np.linalg.norm(T[:3, 3]) <= max_baseline:
        return None
    return np.asarray(K1, np.float64) @ T[:3, :3] @ np.linalg.inv(np.asarray(K0, np.float64))
