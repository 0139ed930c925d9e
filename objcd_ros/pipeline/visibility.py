"""Could the live camera have seen a keyframe object? (OUT_OF_VIEW vs DISAPPEARED)

The object's viewing rays are the keyframe camera's rays through its box centre
and its four corners; the object lies somewhere on them between ``near`` and
``far`` metres (depth along the keyframe optical axis). If each of those 3D
segments, clipped to the live camera's front (z > 1 cm), projects entirely
outside the live image, the live camera could not see the object wherever it
is: OUT_OF_VIEW. (The centre ray alone would call an object half inside the
live image OUT_OF_VIEW.)
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

_MIN_Z = 0.01


def rays_visible(boxes: np.ndarray, K_kf: np.ndarray, T_map_kf: np.ndarray, K_live: np.ndarray,
                 T_map_live: np.ndarray, live_size: Tuple[int, int], near: float, far: float) -> np.ndarray:
    """(N,) bool: some point of box i's centre or corner rays between near and far projects into
    the live image."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros(0, bool)
    x0, y0, x1, y1 = boxes.T
    pts = np.stack([np.stack([(x0 + x1) / 2, (y0 + y1) / 2], 1), np.stack([x0, y0], 1), np.stack([x1, y0], 1),
                    np.stack([x0, y1], 1), np.stack([x1, y1], 1)], 1)  # (N, 5, 2)
    seen = _points_visible(pts.reshape(-1, 2), K_kf, T_map_kf, K_live, T_map_live, live_size, near, far)
    return seen.reshape(-1, 5).any(axis=1)


def _points_visible(uv: np.ndarray, K_kf: np.ndarray, T_map_kf: np.ndarray, K_live: np.ndarray,
                    T_map_live: np.ndarray, live_size: Tuple[int, int], near: float, far: float) -> np.ndarray:
    """(M,) bool: some point of the keyframe ray through pixel uv[i] between near and far
    projects into the live image."""
    n = len(uv)
    h, w = live_size
    uv1 = np.concatenate([uv, np.ones((n, 1))], 1)
    rays = np.linalg.solve(K_kf, uv1.T).T  # (N, 3) with z = 1
    T = np.linalg.inv(T_map_live) @ T_map_kf  # keyframe camera -> live camera
    R, t = T[:3, :3], T[:3, 3]
    a = (rays * near) @ R.T + t
    b = (rays * far) @ R.T + t
    front = (a[:, 2] >= _MIN_Z) | (b[:, 2] >= _MIN_Z)
    # clip the segment to z >= MIN_Z
    dz = b[:, 2] - a[:, 2]
    s = np.divide(_MIN_Z - a[:, 2], dz, out=np.zeros(n), where=dz != 0)[:, None]
    c = a + s * (b - a)
    a = np.where((a[:, 2] < _MIN_Z)[:, None], c, a)
    b = np.where((b[:, 2] < _MIN_Z)[:, None], c, b)
    pa, pb = a @ K_live.T, b @ K_live.T
    za = np.where(front, pa[:, 2], 1.0)
    zb = np.where(front, pb[:, 2], 1.0)
    p0, p1 = pa[:, :2] / za[:, None], pb[:, :2] / zb[:, None]
    return front & _segments_touch_rect(p0, p1, float(w), float(h))


def _segments_touch_rect(p0: np.ndarray, p1: np.ndarray, w: float, h: float) -> np.ndarray:
    """Liang-Barsky, vectorized: does segment p0[i]-p1[i] touch [0, w] x [0, h]?"""
    d = p1 - p0
    t0 = np.zeros(len(p0))
    t1 = np.ones(len(p0))
    ok = np.ones(len(p0), bool)
    for p, q in ((-d[:, 0], p0[:, 0]), (d[:, 0], w - p0[:, 0]), (-d[:, 1], p0[:, 1]), (d[:, 1], h - p0[:, 1])):
        zero = p == 0
        ok &= ~(zero & (q < 0))
        t = np.divide(q, p, out=np.zeros_like(q), where=~zero)
        t0 = np.where(~zero & (p < 0), np.maximum(t0, t), t0)
        t1 = np.where(~zero & (p > 0), np.minimum(t1, t), t1)
    return ok & (t0 <= t1)


def ray_visible(box: np.ndarray, K_kf: np.ndarray, T_map_kf: np.ndarray, K_live: np.ndarray,
                T_map_live: np.ndarray, live_size: Tuple[int, int], near: float, far: float) -> bool:
    """``rays_visible`` for one box."""
    return bool(rays_visible(np.asarray(box)[None], K_kf, T_map_kf, K_live, T_map_live, live_size, near, far)[0])
