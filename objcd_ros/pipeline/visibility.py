"""Could the live camera have seen a keyframe object? (OUT_OF_VIEW vs DISAPPEARED)

The object's viewing ray is the keyframe camera's ray through its box centre;
the object lies somewhere on it between ``near`` and ``far`` metres (depth along
the keyframe optical axis). If that 3D segment, clipped to the live camera's
front (z > 1 cm), projects entirely outside the live image, the live camera
could not see the object wherever on the ray it is: OUT_OF_VIEW.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

_MIN_Z = 0.01


def _clip_segment_to_rect(p0: np.ndarray, p1: np.ndarray, w: float, h: float) -> bool:
    """Liang-Barsky: does the 2D segment p0-p1 touch [0, w] x [0, h]?"""
    t0, t1 = 0.0, 1.0
    d = p1 - p0
    for p, q in ((-d[0], p0[0]), (d[0], w - p0[0]), (-d[1], p0[1]), (d[1], h - p0[1])):
        if p == 0:
            if q < 0:
                return False
            continue
        t = q / p
        if p < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1:
            return False
    return True


def ray_visible(box: np.ndarray, K_kf: np.ndarray, T_map_kf: np.ndarray, K_live: np.ndarray,
                T_map_live: np.ndarray, live_size: Tuple[int, int], near: float, far: float) -> bool:
    """True when some point of the box-centre ray between near and far projects into the live image."""
    h, w = live_size
    u, v = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    ray = np.linalg.solve(K_kf, np.array([u, v, 1.0]))  # z = 1
    T = np.linalg.inv(T_map_live) @ T_map_kf  # keyframe camera -> live camera
    a = T[:3, :3] @ (ray * near) + T[:3, 3]
    b = T[:3, :3] @ (ray * far) + T[:3, 3]
    if a[2] < _MIN_Z and b[2] < _MIN_Z:
        return False
    if a[2] < _MIN_Z or b[2] < _MIN_Z:  # clip to the front of the live camera
        s = (_MIN_Z - a[2]) / (b[2] - a[2])
        c = a + s * (b - a)
        a, b = (c, b) if a[2] < _MIN_Z else (a, c)
    pa, pb = K_live @ a, K_live @ b
    return _clip_segment_to_rect(pa[:2] / pa[2], pb[:2] / pb[2], float(w), float(h))
