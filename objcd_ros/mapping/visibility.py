"""Which landmarks could a camera (pose + K + image size) see?

Per landmark (position X, metric size w x h): in front and within ``near_m..far_m``
(depth along the optical axis); its projected box (centre = projection of X, sides =
size * f / depth) at least ``min_inside`` inside the image; projected sqrt(w h) at
least ``min_box_px`` (smaller is below what a detector finds); not occluded: the
projected boxes of nearer landmarks (more than 1 m nearer) cover less than
``occlusion_cover`` of its box (the sum of the pairwise overlaps, capped at 1, which
over-counts where occluders overlap each other).

What it cannot know: occluders that are not landmarks (buildings, trees, hedges,
parked or moving traffic, people, anything not mapped or not detected), the true
shape of an object (a landmark is a front-facing box, so a thin pole's box is
taken as solid and a car's length is ignored), lighting, weather and blur, and the
detector's own misses. The same test runs both ways: map landmarks in a live frame,
and a new live object against the survey's keyframes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from .config import MapConfig
from .geometry import to_camera

VISIBLE, BEHIND, OUT_OF_RANGE, OUT_OF_FRAME, TOO_SMALL, OCCLUDED = range(6)
REASONS = ("visible", "behind", "out_of_range", "out_of_frame", "too_small", "occluded")
OCCLUDER_MARGIN_M = 1.0


@dataclass
class Visibility:
    """Per landmark: ``reason`` (VISIBLE .. OCCLUDED), ``boxes`` (N, 4) projected xyxy, ``depth`` (N,)."""

    reason: np.ndarray
    boxes: np.ndarray
    depth: np.ndarray

    @property
    def visible(self) -> np.ndarray:
        return self.reason == VISIBLE


def _project_boxes(X: np.ndarray, size_m: np.ndarray, K: np.ndarray, T_map_cam: np.ndarray
                   ) -> Tuple[np.ndarray, np.ndarray]:
    """((N, 4) projected xyxy boxes, (N,) depths) of map points with metric sizes."""
    Xc = to_camera(X, T_map_cam)
    z = Xc[:, 2]
    zs = np.maximum(z, 1e-3)
    cx = K[0, 0] * Xc[:, 0] / zs + K[0, 2]
    cy = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
    hw = 0.5 * size_m[:, 0] * K[0, 0] / zs
    hh = 0.5 * size_m[:, 1] * K[1, 1] / zs
    return np.stack([cx - hw, cy - hh, cx + hw, cy + hh], 1), z


def visibility(X: np.ndarray, size_m: np.ndarray, K: np.ndarray, T_map_cam: np.ndarray,
               image_size: Tuple[int, int], cfg: MapConfig,
               occluders: Optional[Tuple[np.ndarray, np.ndarray]] = None) -> Visibility:
    """Visibility of N landmarks (``X`` (N, 3), ``size_m`` (N, 2)) from one camera. The landmarks occlude
    each other; with ``occluders`` (positions (M, 3), sizes (M, 2)) only those occlude (the N points are
    then alternatives, e.g. depths along one ray, not objects)."""
    X = np.asarray(X, np.float64).reshape(-1, 3)
    size_m = np.asarray(size_m, np.float64).reshape(-1, 2)
    n = len(X)
    h, w = image_size
    boxes, z = _project_boxes(X, size_m, K, T_map_cam)
    reason = np.full(n, VISIBLE, np.int8)
    reason[z <= 1e-3] = BEHIND
    reason[(reason == VISIBLE) & ((z < cfg.near_m) | (z > cfg.far_m))] = OUT_OF_RANGE
    boxes[reason == BEHIND] = 0.0
    area = np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1e-9)
    ix = np.clip(np.minimum(boxes[:, 2], w) - np.maximum(boxes[:, 0], 0), 0, None)
    iy = np.clip(np.minimum(boxes[:, 3], h) - np.maximum(boxes[:, 1], 0), 0, None)
    reason[(reason == VISIBLE) & (ix * iy / area < cfg.min_inside)] = OUT_OF_FRAME
    reason[(reason == VISIBLE) & (np.sqrt(area) < cfg.min_box_px)] = TOO_SMALL
    cand = np.flatnonzero(reason == VISIBLE)
    if occluders is None:
        ob, oz = boxes[cand], z[cand]
    else:
        OX = np.asarray(occluders[0], np.float64).reshape(-1, 3)
        ob, oz = _project_boxes(OX, np.asarray(occluders[1], np.float64).reshape(-1, 2), K, T_map_cam)
        ob, oz = ob[oz > 1e-3], oz[oz > 1e-3]
    if len(cand) and len(ob) > (occluders is None):
        b = boxes[cand]
        ox = np.clip(np.minimum(b[:, None, 2], ob[None, :, 2]) - np.maximum(b[:, None, 0], ob[None, :, 0]), 0, None)
        oy = np.clip(np.minimum(b[:, None, 3], ob[None, :, 3]) - np.maximum(b[:, None, 1], ob[None, :, 1]), 0, None)
        nearer = oz[None, :] < z[cand][:, None] - OCCLUDER_MARGIN_M  # [i, j]: occluder j is in front of i
        cover = np.minimum((ox * oy * nearer).sum(1) / area[cand], 1.0)
        reason[cand[cover >= cfg.occlusion_cover]] = OCCLUDED
    return Visibility(reason, boxes, z)


def frustum_aabb(K: np.ndarray, T_map_cam: np.ndarray, image_size: Tuple[int, int], far_m: float
                 ) -> Tuple[np.ndarray, np.ndarray]:
    """(lo, hi) map-frame axis-aligned bounds of the viewing frustum up to ``far_m`` (R*Tree query box)."""
    h, w = image_size
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64)
    rays = np.linalg.solve(K, np.concatenate([corners, np.ones((4, 1))], 1).T).T * far_m
    pts = np.vstack([np.zeros((1, 3)), rays]) @ T_map_cam[:3, :3].T + T_map_cam[:3, 3]
    return pts.min(0), pts.max(0)


def covered_by(boxes: np.ndarray, by: np.ndarray, cfg: MapConfig, larger: float = 1.5) -> np.ndarray:
    """(N,) bool: each projected box is covered (at least ``occlusion_cover``, the sum of the overlaps) by
    detected boxes ``by`` (M, 4) at least ``larger`` times its area whose bottom edge is not above its
    own (on a flat street the nearer of two standing objects reaches lower in the image): something
    nearer and detected, not a landmark (a parked car in front of a cone), hides it; a missing
    detection there says nothing. A bigger box behind it (a billboard behind a bollard) does not."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    o = np.asarray(by, np.float64).reshape(-1, 4)
    if not len(b) or not len(o):
        return np.zeros(len(b), bool)
    area = lambda z: np.maximum((z[:, 2] - z[:, 0]) * (z[:, 3] - z[:, 1]), 1e-9)  # noqa: E731
    ab, ao = area(b), area(o)
    ox = np.clip(np.minimum(b[:, None, 2], o[None, :, 2]) - np.maximum(b[:, None, 0], o[None, :, 0]), 0, None)
    oy = np.clip(np.minimum(b[:, None, 3], o[None, :, 3]) - np.maximum(b[:, None, 1], o[None, :, 1]), 0, None)
    big = (ao[None, :] >= larger * ab[:, None]) & (o[None, :, 3] >= b[:, None, 3] - 0.1 * (b[:, 3] - b[:, 1])[:, None])
    return np.minimum((ox * oy * big).sum(1) / ab, 1.0) >= cfg.occlusion_cover
