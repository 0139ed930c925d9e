"""Tentative survey landmarks as viewing rays: evidence without a position.

A landmark the survey saw in one keyframe (or with too little parallax) has no position,
but its keyframe box fixes a ray and, with the metric size of its category (the
survey's own triangulated landmarks of that category), a depth interval along it.
Per live frame (``RayLandmark.evidence``):
- *seen*: a live detection of its category lies within ``assoc_gate`` box sizes of the
  ray's image between ``near_m`` and ``far_m`` with a size that agrees (within
  ``size_ratio_gate``) with the keyframe box's metric size at that depth;
- *missed*: no such detection, the survey detected it in at least ``ray_min_views_missed``
  keyframes (a single survey detection may be a detector's phantom), and the object would be visible (``visibility``, the
  positioned landmarks as occluders) at every depth of its size interval: wherever
  along the ray it is, the camera should see it;
- otherwise nothing.
So a tentative landmark can still be decided UNCHANGED or DISAPPEARED (evidence.decide)
and it explains a live detection on its ray (no duplicate new object).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .config import MapConfig
from .evidence import Landmark
from .geometry import box_size, centre, project, touches_border
from .visibility import covered_by, visibility

RAY_SAMPLES = 16  # depths along the ray for the "seen" test (geometric spacing)
PRIOR_SAMPLES = 6  # depths of the size interval for the "missed" test
PRIOR_SPREAD = 1.35  # the size interval for "missed": category median / spread .. median * spread
SEEN_SPREAD = 2.2  # the depth interval for "seen" (wider: a detection anywhere there is the object)


@dataclass
class RayLandmark:
    """A tentative landmark: its keyframe box's ray sampled at depths (points (k, 3) and the box's metric
    size there (k, 2)); ``prior`` marks the samples inside its category's size interval."""

    lm: Landmark
    points: np.ndarray
    sizes: np.ndarray
    prior: np.ndarray

    def on_ray(self, X: np.ndarray, radius: float) -> bool:
        """X (a positioned landmark) within ``radius`` of the sampled ray segment: the same object twice
        (cached per position: landmarks do not move during a drive)."""
        cache = self.__dict__.setdefault("_on", {})
        key = (float(X[0]), float(X[1]), float(X[2]), radius)
        if key not in cache:
            cache[key] = bool(np.min(np.linalg.norm(self.points - np.asarray(X, np.float64)[None], axis=1)) <= radius)
        return cache[key]

    def evidence(self, boxes: np.ndarray, categories: Sequence[str], K: np.ndarray, T: np.ndarray,
                 image_size: Tuple[int, int], occluders: Tuple[np.ndarray, np.ndarray], cfg: MapConfig,
                 owners: Sequence[Optional[np.ndarray]] = ()) -> Tuple[str, int]:
        """("same", detection index) / ("missed", -1) / ("", -1) for one live frame. ``owners``: per
        detection the position of the landmark it was associated with (None: free); a detection owned by
        a landmark off this ray is that other object (a row of look-alikes along the street) and says
        nothing about this one."""
        uv, z = project(self.points, K, T)
        h, w = image_size
        front = (z > cfg.near_m) & (uv[:, 0] > -0.5 * w) & (uv[:, 0] < 1.5 * w) & (uv[:, 1] > -0.5 * h) & \
            (uv[:, 1] < 1.5 * h)
        if not front.any():  # the ray is nowhere near this view
            return "", -1
        px = np.sqrt(self.sizes.prod(1)) * K[0, 0] / np.maximum(z, 1e-3)  # projected sqrt(w h) per depth
        radius = max(cfg.explain_radius_m, float(np.max(self.sizes[self.prior], initial=0.0)))
        js = np.array([j for j, c in enumerate(categories) if c == self.lm.category
                       and (j >= len(owners) or owners[j] is None or self.on_ray(owners[j], radius))], int)
        if len(js):
            bs = box_size(np.asarray(boxes, np.float64)[js])  # (m,)
            e = np.linalg.norm(uv[:, None] - centre(np.asarray(boxes, np.float64)[js])[None], axis=2) / bs[None]
            ok = front[:, None] & (e <= cfg.assoc_gate) & \
                (np.abs(np.log(bs[None] / np.maximum(px, 1e-6)[:, None])) <= math.log(cfg.size_ratio_gate))
            if ok.any():
                e = np.where(ok, e, np.inf)
                return "same", int(js[int(np.argmin(e.min(0)))])
        if len([o for o in self.lm.observations if o.source == "map"]) < cfg.ray_min_views_missed:
            return "", -1  # one survey detection may be a phantom: its absence proves nothing
        P = self.points[self.prior]
        vis = visibility(P, self.sizes[self.prior], K, T, image_size, cfg, occluders=occluders)
        hidden = covered_by(vis.boxes, boxes, cfg).any()  # a detected object in front at some depth
        return ("missed", -1) if len(P) and bool(vis.visible.all()) and not hidden else ("", -1)


def size_prior(landmarks: Sequence[Landmark]) -> Dict[str, float]:
    """Median metric sqrt(w h) per category of the positioned survey landmarks (two or more of it)."""
    per: Dict[str, List[float]] = {}
    for lm in landmarks:
        if lm.X is not None and lm.origin == "map" and np.all(np.asarray(lm.size_m) > 0):
            per.setdefault(lm.category, []).append(float(np.sqrt(np.prod(lm.size_m))))
    return {c: float(np.median(v)) for c, v in per.items() if len(v) >= 2}


def ray_landmark(lm: Landmark, keyframes: Dict[int, Tuple[Tuple[int, int], np.ndarray, np.ndarray]],
                 prior: Dict[str, float], cfg: MapConfig) -> Optional[RayLandmark]:
    """The ray of a tentative landmark's largest keyframe box not cut by the border (None: no such box,
    no keyframe pose, or no size prior for its category)."""
    best = None
    for o in lm.observations:
        kf = keyframes.get(o.stamp_ns)
        if o.source != "map" or kf is None or touches_border(o.box, kf[0]):
            continue
        if best is None or box_size(o.box) > box_size(best[0].box):
            best = (o, kf)
    if best is None:
        return None
    (o, (_size, K, T)) = best
    b = np.asarray(o.box, np.float64)
    z_at = _depth_from_views(lm, keyframes, T, cfg)
    if z_at is None and lm.category in prior:  # the depth where the box has the category's median size
        z_at = prior[lm.category] * K[0, 0] / float(box_size(b))
    if z_at is None:
        return None
    z = np.geomspace(z_at / SEEN_SPREAD, z_at * SEEN_SPREAD, RAY_SAMPLES)
    zp = np.geomspace(z_at / PRIOR_SPREAD, z_at * PRIOR_SPREAD, PRIOR_SAMPLES)
    z = np.concatenate([z, zp])
    keep = (z >= cfg.near_m) & (z <= cfg.far_m)
    if not keep[RAY_SAMPLES:].any():
        return None
    u, v = centre(b)
    d = np.linalg.solve(K, np.array([u, v, 1.0]))  # camera ray with unit depth
    pts = (d[None] * z[:, None]) @ T[:3, :3].T + T[:3, 3]
    wh = np.stack([(b[2] - b[0]) * z / K[0, 0], (b[3] - b[1]) * z / K[1, 1]], 1)
    mask = np.zeros(len(z), bool)
    mask[RAY_SAMPLES:] = True
    return RayLandmark(lm, pts[keep], wh[keep], mask[keep])


def _depth_from_views(lm: Landmark, keyframes: Dict[int, Tuple[Tuple[int, int], np.ndarray, np.ndarray]],
                      T: np.ndarray, cfg: MapConfig) -> Optional[float]:
    """Depth (in the keyframe with pose T) of the point its survey views triangulate, when it has two or
    more (too little parallax for a position, enough for a depth interval); None otherwise."""
    from .tracks import Detection, View, fit

    vs = [(View(o.stamp_ns, keyframes[o.stamp_ns][1], keyframes[o.stamp_ns][2], keyframes[o.stamp_ns][0]),
           Detection(np.asarray(o.box, np.float64), o.category)) for o in lm.observations
          if o.source == "map" and o.stamp_ns in keyframes]
    if len(vs) < 2:
        return None
    X, errs, _ratio = fit([v for v, _ in vs], [d for _, d in vs], cfg)
    if X is None or errs.max() > cfg.track_gate:
        return None
    z = float(project(X[None], np.eye(3), T)[1][0])
    return z if cfg.near_m <= z <= cfg.far_m else None
