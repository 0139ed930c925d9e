"""Detections of posed views tracked into physical objects and triangulated.

The same tracker builds the survey's landmarks (views = map keyframes) and the
drive's candidate new objects (views = live frames). Per new view, detections are
assigned to tracks (Hungarian, scipy) by a cost that is finite only when the pair
is geometrically consistent: the track's point re-triangulated with the new box
reprojects within ``track_gate`` box sizes into every view, lies ``near_m..far_m``
in front of every camera, and gives metric sizes that agree within
``size_ratio_gate``; the same category; plus ``appearance_weight * (1 - cos)`` of
the RoI embeddings to break ties. ``finish()`` re-triangulates every track with
all its views, removes views that fail the reprojection gate (each becomes a
single-view track: kept, never dropped) and says which tracks are triangulated
(>= ``min_views`` views, parallax >= ``min_parallax_deg``). Per view only the open tracks
(``max_gap``) are gated, all at once (``gate_all``: the per-track ``_gate``'s very answers).
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

from .config import MapConfig
from .geometry import (box_size, centre, fit_box, metric_size, parallax_deg, position_sigma, project, projection_matrix,
                       ray_directions, touches_border, triangulate)

_INF = 1e9
BORDER_SLACK = 3.0
LOOKAHEAD_PENALTY = 2.0


@dataclass
class View:
    """A posed image: stamp, K, ``T_map_cam``, (height, width) and its order in the sequence."""

    stamp_ns: int
    K: np.ndarray
    T: np.ndarray
    size: Tuple[int, int]
    index: int = 0

    @property
    def P(self) -> np.ndarray:
        if not hasattr(self, "_P"):
            self._P = projection_matrix(self.K, self.T)
        return self._P


@dataclass
class Detection:
    """One detected box of a view: category, score, unit RoI embedding (or None), index in its view."""

    box: np.ndarray
    category: str
    score: float = 1.0
    emb: Optional[np.ndarray] = None
    det_index: int = -1


@dataclass
class Track:
    """Views of one object. ``X`` (map frame) once triangulated: the point of its box-centre rays (what
    tracking and association compare with box centres); ``centre`` after ``finish`` (``box_position`` 1)
    the centre of its fitted 3D box (``geometry.fit_box``, None when the fit fails), the reported
    position; ``err`` mean reprojection error in box sizes; ``ok`` after ``finish``: triangulated with
    enough views and parallax."""

    views: List[View] = field(default_factory=list)
    dets: List[Detection] = field(default_factory=list)
    X: Optional[np.ndarray] = None
    err: float = math.inf
    ok: bool = False
    sigma_m: float = math.inf
    size_m: Optional[np.ndarray] = None
    parallax: float = 0.0
    ray_ends: Optional[np.ndarray] = None  # cache of _gate
    centre: Optional[np.ndarray] = None

    @property
    def last_index(self) -> int:
        return self.views[-1].index

    @property
    def category(self) -> str:
        """The majority category of its detections (cached per detection count)."""
        if getattr(self, "_cat_n", -1) != len(self.dets):
            self._cat = Counter(d.category for d in self.dets).most_common(1)[0][0]
            self._cat_n = len(self.dets)
        return self._cat

    def embedding(self) -> Optional[np.ndarray]:
        embs = [d.emb for d in self.dets if d.emb is not None]
        if not embs:
            return None
        m = np.mean(embs, 0)
        return m / max(float(np.linalg.norm(m)), 1e-12)


def fit(views: Sequence[View], dets: Sequence[Detection], cfg: MapConfig
        ) -> Tuple[Optional[np.ndarray], np.ndarray, float]:
    """(X, per-view reprojection errors in box sizes, size ratio) of a point seen in these views;
    X None when degenerate or behind / outside ``near_m..far_m`` of some camera. A box cut by the
    image border has a biased centre and size: it weighs 0.2 in the triangulation, its error counts
    at 1 / BORDER_SLACK and it is left out of the size ratio; with ``cut_box_size`` it bounds the ratio from
    above (a part of the object is no larger than the whole: a near object's cut box on a far object's ray
    is no view of it)."""
    boxes = np.array([d.box for d in dets], np.float64)
    uv = centre(boxes)
    cut = np.array([touches_border(d.box, v.size) for v, d in zip(views, dets)])
    X = triangulate(uv, [v.P for v in views], np.where(cut, 0.2, 1.0) / box_size(boxes))
    n = len(views)
    if X is None:
        return None, np.full(n, _INF), _INF
    R = np.array([v.T[:3, :3] for v in views])
    t = np.array([v.T[:3, 3] for v in views])
    Ks = np.array([v.K for v in views])
    Xc = np.einsum("nij,ni->nj", R, X[None] - t)  # (n, 3) in each camera
    z = Xc[:, 2]
    if np.any(z < cfg.near_m) or np.any(z > cfg.far_m):
        return None, np.full(n, _INF), _INF
    p = Xc[:, :2] / z[:, None] * Ks[:, [0, 1], [0, 1]] + Ks[:, [0, 1], [2, 2]]
    errs = np.linalg.norm(p - uv, axis=1) / box_size(boxes) / np.where(cut, BORDER_SLACK, 1.0)
    wh = np.maximum(boxes[:, 2:] - boxes[:, :2], 1e-6) * z[:, None] / Ks[:, [0, 1], [0, 1]]
    sizes = np.sqrt(wh.prod(1))
    whole = sizes[~cut]
    if not len(whole):
        return X, errs, 1.0
    top = sizes.max() if cfg.cut_box_size else whole.max()  # a part of the object is no larger than the whole
    return X, errs, float(max(whole.max(), top) / max(whole.min(), 1e-9))


def _sigma(X: np.ndarray, errs: np.ndarray, views: Sequence[View], dets: Sequence[Detection]) -> float:
    """1-sigma position uncertainty (m) of X from these views, at their RMS reprojection error in pixels
    (at least 1 px)."""
    px = errs * box_size(np.array([d.box for d in dets]))
    return position_sigma(X, [v.K for v in views], [v.T for v in views], max(1.0, float(np.sqrt(np.mean(px ** 2)))))


def _segment_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N,) distances of points c (N, 2) from the segment a-b."""
    d = b - a
    u = np.clip((c - a) @ d / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.linalg.norm(a + u[:, None] * d - c, axis=1)


def _gate(t: Track, view: View, centres: np.ndarray, sizes: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """(N,) bool: detections (centres, box sizes) near enough to be worth a fit: within two gates of
    the track's point, or (one view) of the image of its viewing ray between near_m and far_m."""
    lim = 2 * cfg.track_gate * sizes
    if t.X is not None:
        p, z = project(t.X[None], view.K, view.T)
        return (z[0] > 0) & (np.linalg.norm(centres - p[0], axis=1) <= lim)
    if len(t.views) != 1:
        return np.ones(len(centres), bool)
    Xc = (_ray_ends(t, cfg) - view.T[:3, 3]) @ view.T[:3, :3]
    if Xc[0, 2] < 1e-3 and Xc[1, 2] < 1e-3:
        return np.zeros(len(centres), bool)
    for i, j in ((0, 1), (1, 0)):  # clip the segment to the front of the camera
        if Xc[i, 2] < 1e-3:
            Xc[i] = Xc[i] + (1e-3 - Xc[i, 2]) / (Xc[j, 2] - Xc[i, 2]) * (Xc[j] - Xc[i])
    a, b = (Xc[:, :2] / Xc[:, 2:3]) * np.array([view.K[0, 0], view.K[1, 1]]) + view.K[:2, 2]
    return _segment_distance(a, b, centres) <= lim


def _ray_ends(t: Track, cfg: MapConfig) -> np.ndarray:
    """(2, 3) a single-view track's viewing ray between near_m and far_m, map frame (cached on the track)."""
    if t.ray_ends is None:
        va = t.views[0]
        ray = ray_directions(centre(t.dets[0].box)[None], va.K, va.T)[0]
        t.ray_ends = va.T[:3, 3] + ray[None] * np.array([[cfg.near_m], [cfg.far_m]])
    return t.ray_ends


def gate_all(tracks: Sequence[Track], view: View, centres: np.ndarray, sizes: np.ndarray, cfg: MapConfig
             ) -> np.ndarray:
    """(tracks, N) bool: ``_gate`` of every track at once (one numpy pass for the tracks with a point, one
    for the single-view rays; the same arithmetic per element, so the same answers)."""
    n, N = len(tracks), len(centres)
    out = np.ones((n, N), bool)
    if not n or not N:
        return out
    lim = 2 * cfg.track_gate * sizes
    pts = [k for k, t in enumerate(tracks) if t.X is not None]
    if pts:
        p, z = _project_each(np.array([tracks[k].X for k in pts]), view)  # (P, 2), (P,)
        dx, dy = centres[None, :, 0] - p[:, None, 0], centres[None, :, 1] - p[:, None, 1]
        out[pts] = (z[:, None] > 0) & (np.sqrt(dx * dx + dy * dy) <= lim[None])
    rays = [k for k, t in enumerate(tracks) if t.X is None and len(t.views) == 1]
    if rays:
        ends = np.array([_ray_ends(tracks[k], cfg) for k in rays])  # (M, 2, 3)
        out[rays] = _ray_gate(ends, view, centres, lim)
    return out


def _project_each(X: np.ndarray, view: View) -> Tuple[np.ndarray, np.ndarray]:
    """``geometry.project`` of each point (P, 3) on its own: one stacked (1, 3) @ (3, 3) product per point,
    the floats of P single-point calls (a (P, 3) product may round differently)."""
    R, t = view.T[:3, :3], view.T[:3, 3]
    Xc = np.matmul((X - t)[:, None, :], R)[:, 0]
    z = Xc[:, 2]
    zc = np.where(np.abs(z) < 1e-3, 1e-3, z)
    uv = (Xc[:, :2] / zc[:, None]) * np.array([view.K[0, 0], view.K[1, 1]]) + np.array([view.K[0, 2], view.K[1, 2]])
    return uv, z


def _ray_gate(ends: np.ndarray, view: View, centres: np.ndarray, lim: np.ndarray) -> np.ndarray:
    """(M, N) bool: detections within ``lim`` of the image of each ray segment ``ends`` (M, 2, 3), clipped
    to the front of the camera (``_gate``'s single-view branch for M rays at once)."""
    R, t = view.T[:3, :3], view.T[:3, 3]
    Xc = np.matmul(ends - t, R)  # (M, 2, 3): one (2, 3) @ (3, 3) product per ray, as in _gate
    za, zb = Xc[:, 0, 2], Xc[:, 1, 2]
    behind = (za < 1e-3) & (zb < 1e-3)
    for i, j in ((0, 1), (1, 0)):  # clip the segment to the front of the camera
        zi, zj = Xc[:, i, 2], Xc[:, j, 2]
        cut = (zi < 1e-3) & ~behind
        if cut.any():
            k = np.flatnonzero(cut)
            Xc[k, i] = Xc[k, i] + ((1e-3 - zi[k]) / (zj[k] - zi[k]))[:, None] * (Xc[k, j] - Xc[k, i])
    z = np.where(behind[:, None], 1.0, Xc[:, :, 2])
    f, c0 = np.array([view.K[0, 0], view.K[1, 1]]), view.K[:2, 2]
    ab = (Xc[:, :, :2] / z[:, :, None]) * f + c0  # (M, 2, 2)
    a, b = ab[:, 0], ab[:, 1]
    d = b - a  # (M, 2)
    dd = np.maximum(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1], 1e-12)
    ca = centres[None] - a[:, None]  # (M, N, 2)
    # one (N, 2) @ (2, 1) product per ray: the floats of _segment_distance's (N, 2) @ (2,)
    u = np.clip(np.matmul(ca, d[:, :, None])[..., 0] / dd[:, None], 0.0, 1.0)
    ex = a[:, None, 0] + u * d[:, None, 0] - centres[None, :, 0]
    ey = a[:, None, 1] + u * d[:, None, 1] - centres[None, :, 1]
    return ~behind[:, None] & (np.sqrt(ex * ex + ey * ey) <= lim[None])


def cosine(a: Optional[np.ndarray], b: Optional[np.ndarray]) -> float:
    """Cosine similarity of unit embeddings; 1 when either is missing (no information)."""
    if a is None or b is None:
        return 1.0
    return float(np.dot(a, b))


class Tracker:
    """Tracks detections over a sequence of views (``add``), then ``finish``."""

    def __init__(self, cfg: MapConfig, max_gap: Optional[int] = None) -> None:
        self.cfg = cfg
        self.max_gap = cfg.max_gap_views if max_gap is None else int(max_gap)
        self.tracks: List[Track] = []
        self._open: List[int] = []  # tracks that may still take a view (ascending), see _open_tracks
        self._high = -math.inf  # the highest view index added so far

    def _cost(self, t: Track, view: View, det: Detection, ahead: Sequence[Tuple[View, Sequence[Detection]]]
              ) -> float:
        cfg = self.cfg
        views, dets = t.views[-3:] + [view], t.dets[-3:] + [det]
        X, errs, ratio = fit(views, dets, cfg)
        if X is None or errs.max() > cfg.track_gate or ratio > cfg.size_ratio_gate:
            return _INF
        cost = errs.mean() + 2.0 * math.log(ratio) + cfg.appearance_weight * (1 - cosine(t.embedding(), det.emb))
        if len(t.views) == 1:  # two views always agree along the epipolar line: ask the views ahead
            cost += self._lookahead(X, det, view, [a for a in ahead if a[0].index != t.views[0].index])
        return float(cost)

    def _lookahead(self, X: np.ndarray, det: Detection, view: View,
                   ahead: Sequence[Tuple[View, Sequence[Detection]]]) -> float:
        """0 when the neighbouring views that should see X (its box, at the size ``det`` gives it, well
        inside the image and large enough) have a same-category box of that size there; else
        LOOKAHEAD_PENALTY times the share of those views without one."""
        cfg = self.cfg
        z0 = float(project(X[None], view.K, view.T)[1][0])
        size = float(box_size(det.box)) * z0 / view.K[0, 0]  # metric sqrt(w h)
        tried = hits = 0
        for v, dets in ahead:
            p, z = project(X[None], v.K, v.T)
            h, w = v.size
            if not cfg.near_m <= z[0] <= cfg.far_m:
                continue
            px = size * v.K[0, 0] / z[0]
            if px < cfg.min_box_px or not (px <= p[0, 0] <= w - px and px <= p[0, 1] <= h - px):
                continue
            tried += 1
            boxes = np.array([d.box for d in dets if d.category == det.category]).reshape(-1, 4)
            if len(boxes):
                bs = box_size(boxes)
                ok = (np.linalg.norm(centre(boxes) - p[0], axis=1) / bs <= cfg.track_gate) & \
                     (np.abs(np.log(bs / px)) <= math.log(cfg.size_ratio_gate))
                hits += bool(ok.any())
        return 0.0 if tried == 0 else LOOKAHEAD_PENALTY * (1 - hits / tried)

    def add(self, view: View, dets: Sequence[Detection],
            ahead: Sequence[Tuple[View, Sequence[Detection]]] = ()) -> List[int]:
        """Assign the view's detections to tracks (new ones where none fits); track index per detection.
        ``ahead``: neighbouring views and their detections when known (the survey: the views before
        and after): a two-view pairing must then be confirmed by them."""
        from scipy.optimize import linear_sum_assignment

        live = self._open_tracks(view.index)
        out = [-1] * len(dets)
        if live and dets:
            C = np.full((len(live), len(dets)), _INF)
            cs = centre(np.array([d.box for d in dets]))
            bs = box_size(np.array([d.box for d in dets]))
            cats = np.array([d.category for d in dets])
            tracks = [self.tracks[i] for i in live]
            tcats = np.array([t.category for t in tracks])
            ok = (tcats[:, None] == cats[None]) & gate_all(tracks, view, cs, bs, self.cfg)
            for r, c in zip(*np.nonzero(ok)):
                C[r, c] = self._cost(tracks[r], view, dets[c], ahead)
            rows, cols = linear_sum_assignment(C)
            for r, c in zip(rows, cols):
                if C[r, c] < _INF:
                    out[c] = live[r]
        for j, d in enumerate(dets):
            if out[j] < 0:
                self.tracks.append(Track())
                out[j] = len(self.tracks) - 1
                self._open.append(out[j])
            t = self.tracks[out[j]]
            t.views.append(view)
            t.dets.append(d)
            if len(t.views) >= 2:
                X, errs, _ = fit(t.views[-4:], t.dets[-4:], self.cfg)
                if X is not None:
                    t.X = X
        return out

    def _open_tracks(self, index: int) -> List[int]:
        """Indices of the tracks whose last view is at most ``max_gap`` views before ``index``, ascending.
        Views come in ascending index order (a survey, a drive), so a track that fell out stays out and the
        scan covers the open tracks only, not the drive's every track; a view out of order scans them all."""
        if index < self._high:
            self._open = list(range(len(self.tracks)))  # this view may extend any of them: rescan next time
            return [i for i, t in enumerate(self.tracks) if index - t.last_index <= self.max_gap]
        self._high = index
        self._open = [i for i in self._open if index - self.tracks[i].last_index <= self.max_gap]
        return list(self._open)

    def finish(self) -> List[Track]:
        """Final triangulation with reprojection gating; returns all tracks (split-off views included)."""
        done: List[Track] = []
        queue = list(self.tracks)
        while queue:
            t = queue.pop()
            split = self._refine(t)
            done.append(t)
            queue.extend(split)
        self.tracks = done
        self._open, self._high = list(range(len(done))), -math.inf  # the tracks are in a new order
        return done

    def absorb(self, anchor_views: int = 3) -> int:
        """After ``finish``: fragments of one object rejoin it. A track that is tentative, or triangulated
        from fewer views than a triangulated track it fits, joins that track whole (one of the two with
        ``anchor_views`` views or more: a third view always fits a two-view track in a row of look-alikes);
        then each view of the short tracks left (fewer than ``anchor_views`` views) moves to a triangulated
        track of ``anchor_views`` or more views it fits. "Fits" (``_fits``): same category, no view of the same
        image, the joint fit keeps every view within the reprojection and size gates and the point within
        ``max_sigma_m``; and only when exactly one track fits (a look-alike's view between two stays). The
        tracks that changed are refined again. Returns the views moved."""
        touched: set = set()
        moved = 0
        ok = sorted((t for t in self.tracks if t.ok), key=lambda t: -len(t.views))
        for s in sorted(self.tracks, key=lambda t: len(t.views)):
            if not s.views or (s.ok and id(s) in touched):
                continue
            fits = [a for a in ok if a is not s and a.views and (not s.ok or len(s.views) < len(a.views))
                    and max(len(a.views), len(s.views)) >= anchor_views and self._fits(a, s.views, s.dets)]
            if len(fits) == 1:
                a = fits[0]
                moved += len(s.views)
                a.views, a.dets = a.views + s.views, a.dets + s.dets
                s.views, s.dets = [], []
                touched.update((id(a), id(s)))
        anchors = [t for t in ok if len(t.views) >= anchor_views]
        for s in sorted((t for t in self.tracks if 0 < len(t.views) < anchor_views), key=lambda t: len(t.views)):
            for k in range(len(s.views) - 1, -1, -1):
                fits = [a for a in anchors if a is not s and self._fits(a, s.views[k:k + 1], s.dets[k:k + 1])]
                if len(fits) == 1:
                    fits[0].views.append(s.views.pop(k))
                    fits[0].dets.append(s.dets.pop(k))
                    moved += 1
                    touched.update((id(fits[0]), id(s)))
        if not moved:
            return 0
        queue = [t for t in self.tracks if id(t) in touched and t.views]
        done = [t for t in self.tracks if id(t) not in touched]
        while queue:
            t = queue.pop()
            order = np.argsort([v.index for v in t.views], kind="stable")
            t.views, t.dets = [t.views[i] for i in order], [t.dets[i] for i in order]
            split = self._refine(t)
            done.append(t)
            queue.extend(split)
        self.tracks = done
        self._open, self._high = list(range(len(done))), -math.inf
        return moved

    def _fits(self, a: Track, views: Sequence[View], dets: Sequence[Detection]) -> bool:
        """Whether ``dets`` in ``views`` are more views of the triangulated track ``a``: the same category,
        no view of the same images, its point projects within ``track_gate`` box sizes of every box, and the
        joint fit of all the views keeps each within the reprojection and size gates and the point within
        ``max_sigma_m`` (``a`` stays triangulated)."""
        stamps = {v.stamp_ns for v in a.views}
        if any(d.category != a.category for d in dets) or any(v.stamp_ns in stamps for v in views):
            return False
        for v, d in zip(views, dets):
            p, z = project(a.X[None], v.K, v.T)
            gate = self.cfg.track_gate * float(box_size(d.box[None])[0])
            if z[0] <= 0 or np.linalg.norm(p[0] - centre(d.box[None])[0]) > gate:
                return False
        views, dets = a.views + list(views), a.dets + list(dets)
        X, errs, ratio = fit(views, dets, self.cfg)
        return (X is not None and errs.max() <= self.cfg.track_gate and ratio <= self.cfg.size_ratio_gate
                and _sigma(X, errs, views, dets) <= self.cfg.max_sigma_m)

    def _refine(self, t: Track) -> List[Track]:
        """Gate t's views (worst first); returns the removed views as single-view tracks."""
        cfg = self.cfg
        removed: List[Track] = []
        while len(t.views) >= 2:
            X, errs, ratio = fit(t.views, t.dets, cfg)
            if X is not None and errs.max() <= cfg.track_gate and ratio <= cfg.size_ratio_gate:
                break
            worst = int(np.argmax(errs)) if X is not None else len(t.views) - 1
            removed.append(Track([t.views.pop(worst)], [t.dets.pop(worst)]))
        t.X, t.ok, t.centre = None, False, None
        if len(t.views) >= max(2, cfg.min_views):
            X, errs, _ = fit(t.views, t.dets, cfg)
            if X is not None:
                t.parallax = parallax_deg(X, np.array([v.T[:3, 3] for v in t.views]))
                sigma = _sigma(X, errs, t.views, t.dets)
                if t.parallax >= cfg.min_parallax_deg and sigma <= cfg.max_sigma_m:
                    t.X, t.err, t.ok, t.sigma_m = X, float(errs.mean()), True, sigma
                    t.size_m = np.median([metric_size(d.box, project(X[None], v.K, v.T)[1][0], v.K)
                                          for v, d in zip(t.views, t.dets)], 0)
                    box = None if not cfg.box_position else fit_box(
                        np.array([d.box for d in t.dets]), [v.K for v in t.views], [v.T for v in t.views],
                        [v.size for v in t.views], X, t.size_m[[0, 0, 1]], cfg.near_m)
                    if box is not None:  # the object's 3D centre (reported), not the ray of its box centres
                        t.centre = box[0]
        return removed
