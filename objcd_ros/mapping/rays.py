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
and it explains a live detection on its ray (no duplicate new object). ``RaySet`` checks every
ray in view at once with exactly these answers; ``ray_extent`` is a landmark's box in the
store's ``tentative_rtree`` and ``search_box`` a frame's query box of it.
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


class RaySet:
    """Every tentative landmark's ray of one drive in flat arrays: one projection and one set of array
    operations per live frame for all of them (``evidence``), with exactly the answers of calling
    ``RayLandmark.evidence`` on each ray in view."""

    def __init__(self, rays: Sequence[RayLandmark]) -> None:
        self.rays = list(rays)
        n = [len(r.points) for r in self.rays]
        self.start = np.concatenate([[0], np.cumsum(n)]).astype(int)[:-1]
        self.points = np.concatenate([r.points for r in self.rays]).reshape(-1, 3) if self.rays else np.zeros((0, 3))
        self.sizes = np.concatenate([r.sizes for r in self.rays]).reshape(-1, 2) if self.rays else np.zeros((0, 2))
        self.prior = np.concatenate([r.prior for r in self.rays]).astype(bool) if self.rays else np.zeros(0, bool)
        self.ray_of = np.repeat(np.arange(len(self.rays)), n)
        self.count = np.array(n, int)
        self._code = {c: k for k, c in enumerate(sorted({r.lm.category for r in self.rays}))}
        self.code = np.array([self._code[r.lm.category] for r in self.rays], int)
        self.map_views = np.array([sum(1 for o in r.lm.observations if o.source == "map") for r in self.rays], int)
        self._px_size = np.sqrt(self.sizes.prod(1))  # metric sqrt(w h) per sample
        self._on: Dict[Tuple[float, float, float, float], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.rays)

    def _radius(self, cfg: MapConfig) -> np.ndarray:
        """Per ray the explain radius: ``explain_radius_m`` or its largest prior sample size (cached per
        ``explain_radius_m``: the rays do not change)."""
        key = float(cfg.explain_radius_m)
        if getattr(self, "_radius_key", None) != key:
            big = np.where(self.prior[:, None], self.sizes, 0.0).max(1) if len(self.sizes) else np.zeros(0)
            out = np.zeros(len(self.rays))
            if len(big):
                np.maximum.at(out, self.ray_of, big)
            self._radius_key, self._radius_m = key, np.maximum(cfg.explain_radius_m, out)
        return self._radius_m

    def _on_ray(self, X: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(rays,) X within each ray's radius of its samples (``RayLandmark.on_ray``), cached per position."""
        key = (float(X[0]), float(X[1]), float(X[2]), 0.0)
        d = self._on.get(key)
        if d is None:
            dist = np.linalg.norm(self.points - np.asarray(X, np.float64)[None], axis=1)
            d = self._on[key] = np.minimum.reduceat(dist, self.start) if len(dist) else np.zeros(0)
        return d <= radius

    def evidence(self, boxes: np.ndarray, categories: Sequence[str], K: np.ndarray, T: np.ndarray,
                 image_size: Tuple[int, int], occluders: Tuple[np.ndarray, np.ndarray], cfg: MapConfig,
                 owners: Sequence[Optional[np.ndarray]] = ()) -> List[Tuple[int, str, int]]:
        """(ray index, "same" | "missed", detection index or -1) for the rays with evidence in one live
        frame, by ray index: the rays with a sample in or near the view (in front, within the image
        extended by half its size each side) and ``RayLandmark.evidence``'s answer for each."""
        if not self.rays:
            return []
        h, w = image_size
        uv, z = project(self.points, K, T)
        near = (z > cfg.near_m) & (np.abs(uv[:, 0] - 0.5 * w) < w) & (np.abs(uv[:, 1] - 0.5 * h) < h)
        in_view = np.unique(self.ray_of[near])
        front = (z > cfg.near_m) & (uv[:, 0] > -0.5 * w) & (uv[:, 0] < 1.5 * w) & (uv[:, 1] > -0.5 * h) & \
            (uv[:, 1] < 1.5 * h)
        has_front = np.zeros(len(self.rays), bool)
        has_front[self.ray_of[front]] = True
        todo = in_view[has_front[in_view]]
        if not len(todo):
            return []
        same = self._same(todo, uv, z, front, boxes, categories, K, cfg, owners)
        out: Dict[int, Tuple[int, str, int]] = {int(r): (int(r), "same", j) for r, j in same.items()}
        rest = np.array([r for r in todo if int(r) not in same and self.map_views[r] >= cfg.ray_min_views_missed],
                        int)
        for r in self._missed(rest, boxes, K, T, image_size, occluders, cfg):
            out[int(r)] = (int(r), "missed", -1)
        return [out[k] for k in sorted(out)]

    def _same(self, todo: np.ndarray, uv: np.ndarray, z: np.ndarray, front: np.ndarray, boxes: np.ndarray,
              categories: Sequence[str], K: np.ndarray, cfg: MapConfig, owners: Sequence[Optional[np.ndarray]]
              ) -> Dict[int, int]:
        """{ray: detection} of the rays in ``todo`` a live detection of their category lies on."""
        m = len(categories)
        if not m:
            return {}
        radius = self._radius(cfg)
        codes = np.array([self._code.get(c, -1) for c in categories], int)
        elig = self.code[todo][:, None] == codes[None]
        js = [j for j in range(min(m, len(owners))) if owners[j] is not None]
        if js:
            js = [j for j, a in zip(js, elig[:, js].any(0)) if a]
        if js:  # an owned detection is eligible only for the rays its owner lies on
            elig[:, js] &= np.array([self._on_ray(owners[j], radius) for j in js])[:, todo].T
        rows = np.flatnonzero(elig.any(1))
        if not len(rows):
            return {}
        rs = todo[rows]
        mask = np.zeros(len(self.rays), bool)
        mask[rs] = True
        sel = np.flatnonzero(mask[self.ray_of] & front)  # only samples in front can be "seen"
        pos = np.searchsorted(rs, self.ray_of[sel])  # each sample's ray among rs (each has one in front)
        seg = np.concatenate([[0], np.cumsum(np.bincount(pos, minlength=len(rs)))[:-1]]).astype(int)
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        bs = box_size(b)  # (m,)
        c = centre(b)
        px = self._px_size[sel] * K[0, 0] / np.maximum(z[sel], 1e-3)
        dx, dy = uv[sel, 0][:, None] - c[None, :, 0], uv[sel, 1][:, None] - c[None, :, 1]
        e = np.sqrt(dx * dx + dy * dy) / bs[None]  # (np.linalg.norm's arithmetic: the same floats)
        ok = (e <= cfg.assoc_gate) & elig[rows][pos] & \
            (np.abs(np.log(bs[None] / np.maximum(px, 1e-6)[:, None])) <= math.log(cfg.size_ratio_gate))
        any_ok = np.logical_or.reduceat(ok.any(1), seg)
        best = np.minimum.reduceat(np.where(ok, e, np.inf), seg, axis=0)  # (rays, m)
        return {int(r): int(np.argmin(best[k])) for k, r in enumerate(rs) if any_ok[k]}

    def _samples(self, rs: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(indices of the samples of the rays ``rs`` (ascending), by ray; their sample counts)."""
        mask = np.zeros(len(self.rays), bool)
        mask[rs] = True
        return np.flatnonzero(mask[self.ray_of]), self.count[rs]

    def _missed(self, rest: np.ndarray, boxes: np.ndarray, K: np.ndarray, T: np.ndarray,
                image_size: Tuple[int, int], occluders: Tuple[np.ndarray, np.ndarray], cfg: MapConfig) -> List[int]:
        """The rays in ``rest`` visible at every depth of their size interval and hidden by no detection."""
        if not len(rest):
            return []
        sel = self._samples(rest)[0]
        sel = sel[self.prior[sel]]
        if not len(sel):
            return []
        vis = visibility(self.points[sel], self.sizes[sel], K, T, image_size, cfg, occluders=occluders)
        bad = ~vis.visible | covered_by(vis.boxes, boxes, cfg)
        n_bad = np.zeros(len(self.rays), int)
        np.add.at(n_bad, self.ray_of[sel], bad.astype(int))
        n_prior = np.zeros(len(self.rays), int)
        np.add.at(n_prior, self.ray_of[sel], 1)
        return [int(r) for r in rest if n_prior[r] > 0 and n_bad[r] == 0]


def search_box(K: np.ndarray, T: np.ndarray, image_size: Tuple[int, int], cfg: MapConfig
               ) -> Tuple[np.ndarray, np.ndarray]:
    """(lo, hi) map-frame bounds of where a ray sample can give evidence in a view (``RaySet.evidence``:
    in front, within the image extended by half its size each side) up to depth ``far_m``: the query box
    of the tentative landmarks' index (as ``visibility.frustum_aabb`` is the positioned landmarks')."""
    h, w = image_size
    px = np.array([[-0.5 * w, -0.5 * h], [1.5 * w, -0.5 * h], [-0.5 * w, 1.5 * h], [1.5 * w, 1.5 * h]])
    rays = np.linalg.solve(K, np.concatenate([px, np.ones((4, 1))], 1).T).T * cfg.far_m
    pts = np.vstack([np.zeros((1, 3)), rays]) @ T[:3, :3].T + T[:3, 3]
    return pts.min(0), pts.max(0)


def ray_extent(boxes: Sequence[Sequence[float]], keyframes: Sequence[Tuple[np.ndarray, np.ndarray]],
               depth_m: float) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(lo, hi) map-frame bounds of the viewing rays through the centres of a tentative landmark's
    keyframe boxes (``keyframes[i]`` = (K, T) of ``boxes[i]``'s keyframe) from the camera to ``depth_m``:
    every sample ``ray_landmark`` can place (its depths lie in ``near_m..far_m`` along one of these rays)
    is inside when ``far_m <= depth_m``. None without boxes."""
    pts = []
    for b, (K, T) in zip(boxes, keyframes):
        u, v = centre(np.asarray(b, np.float64))
        d = np.linalg.solve(K, np.array([u, v, 1.0]))
        pts += [T[:3, 3], (d * depth_m) @ T[:3, :3].T + T[:3, 3]]
    if not pts:
        return None
    a = np.array(pts)
    return a.min(0), a.max(0)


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
