"""The visible-landmark query from a pose straight from a map store (R*Tree, then visibility).

``visible_ids`` asks the R*Tree for the boxes that meet the frustum's bounds (``frustum_aabb``),
drops from the bounds alone the landmarks ``visibility`` surely calls not visible (``may_be_visible``:
every point of its box out of the depth range, or too small there even at the largest size its box
allows), reads the exact position and size of the rest (the R*Tree's auxiliary columns, by id:
``MapStore.positions``) and runs ``visibility`` on them. The answer is the one of ``visibility`` on every landmark in the frustum's bounds: a landmark
dropped is neither visible nor an occluder (occluders are the landmarks that pass the range, frame
and size tests). Reading the bounds is cheap (they live in the R*Tree's nodes); the positions are read
for a fraction of the rows (at 100,000 landmarks, about a quarter).
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np

from .config import MapConfig
from .visibility import Visibility, frustum_aabb, visibility

_SLACK = 1e-6  # relative: bounds arithmetic never drops a landmark at the edge of a test


def may_be_visible(bounds: np.ndarray, K: np.ndarray, T: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """(N,) False where ``visibility`` surely says not visible for a landmark anywhere in its R*Tree box
    (``bounds`` (N, 6): min_x, max_x, min_y, max_y, min_z, max_z; the box holds the position and its
    half side is at least half the larger metric side): the box's depth range lies outside
    ``near_m..far_m``, or its largest possible projected sqrt(w h) (the box's side at its nearest depth)
    is below ``min_box_px``."""
    b = np.asarray(bounds, np.float64).reshape(-1, 6)
    if not len(b):
        return np.zeros(0, bool)
    lo, hi = b[:, 0::2], b[:, 1::2]
    axis = T[:3, 2]  # the optical axis in the map frame: depth = (X - t) . axis
    base = -float(T[:3, 3] @ axis)
    zmin = base + np.where(axis > 0, lo, hi) @ axis
    zmax = base + np.where(axis > 0, hi, lo) @ axis
    scale = _SLACK * (1.0 + np.abs(zmin) + np.abs(zmax))
    side = (hi - lo).max(1)  # >= 2 * half side >= the larger metric side >= sqrt(w h)
    f = float(np.sqrt(abs(K[0, 0] * K[1, 1])))
    largest = side * f / np.maximum(zmin - scale, 1e-3)
    return (zmax + scale >= cfg.near_m) & (zmin - scale <= cfg.far_m) & \
        (largest * (1.0 + _SLACK) >= cfg.min_box_px)


def visible_ids(store: Any, view: Any, cfg: MapConfig) -> Tuple[np.ndarray, Optional[Visibility]]:
    """(ids of the landmarks the view could see, their candidates' ``Visibility``), from a ``MapStore``."""
    lo, hi = frustum_aabb(view.K, view.T, view.size, cfg.far_m)
    ids, bounds = store.boxes_in_box(lo, hi)
    ids = ids[may_be_visible(bounds, view.K, view.T, cfg)]
    ids, X, S = store.positions(ids)
    if not len(ids):
        return ids, None
    vis = visibility(X, S, view.K, view.T, view.size, cfg)
    return ids[vis.visible], vis
