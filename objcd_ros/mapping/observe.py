"""One live frame against the map: visible landmarks, association, evidence, candidates.

``Observer.step(live)`` takes a ``LiveFrame`` (the pipeline's live detections, their
embeddings, the EGMNet match probabilities against the nearest keyframe) and:
1. finds the landmarks the camera could see (R*Tree box of the frustum, then
   ``visibility``);
2. assigns live detections to them (Hungarian) by the cost
   ``e + 0.5 |log(size ratio)| + category_mismatch_cost [categories differ]
   + appearance_weight (1 - cos) + egmnet_weight (1 - p)`` where e is the distance of
   the detection's centre from the landmark's projection in box sizes (gated at
   ``assoc_gate``, size ratio at 3) and p the EGMNet match probability of the detection
   with the landmark's own box in the nearest keyframe (0 when the landmark has none there);
3. adds evidence: *same* / *changed* (another category, or the change net's distance
   between the landmark's keyframe RoI and the live RoI above the model's threshold) for
   associated landmarks, *missed* for visible ones left without a detection; per landmark
   the scored views of its category and the sum of their clipped change log-odds
   (``evidence.score_change``);
4. hands the detections left over to a ``Tracker`` over the drive's frames: candidate
   new objects, triangulated at ``finish``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from .config import MapConfig
from .evidence import Counts, Landmark, Observation, view_logodds
from .geometry import box_size, centre, iou, parallax_deg, project, projection_matrix, triangulate
from .rays import RayLandmark, RaySet, ray_landmark, search_box
from .tracks import Detection, Tracker, View
from .visibility import OCCLUDED, Visibility, covered_by, frustum_aabb, visibility

_INF = 1e9
_MAX_LOG_SIZE = math.log(3.0)


_PLACE_VIEWS = 64  # changed views per landmark kept for _check_place
_SAME_VIEWS = 256  # same views per survey landmark kept for update.settle_same
#: same views kept for update.settle_same over all landmarks of a drive (about 1 kB each: a view's pose and
#: a float32 copy of the detection's embedding); beyond it new ones are not kept (``same_views_unkept``)
MAX_SAME_VIEW_ROWS = 200_000


def _unscore(c: Counts, logodds: Optional[float]) -> None:
    """Take a view's change log-odds (None: it was not scored) back out of ``c``."""
    if logodds is not None:
        c.scored -= 1
        c.logodds -= logodds


@dataclass
class LiveFrame:
    """What the map needs of one processed live frame."""

    view: View
    boxes: np.ndarray  # (m, 4) live detections
    categories: List[str]
    scores: np.ndarray
    emb: Optional[np.ndarray]  # (m, C) unit embeddings
    kf_stamp_ns: Optional[int] = None  # the nearest keyframe the pipeline compared with
    kf_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    P: Optional[np.ndarray] = None  # (n_kf, m) EGMNet match probability
    change_distance: Optional[Callable[[List[int], List[int]], np.ndarray]] = None
    change_threshold: float = 0.05
    known_scores: Dict[Tuple[int, int], float] = field(default_factory=dict)  # (kf i, live j): the pipeline's score
    # the change score is the model's calibrated probability (its ``change_score: probability``): only then
    # do views carry change log-odds (``evidence.score_change``); a distance does not
    score_is_probability: bool = True


@dataclass
class FrameStats:
    visible: int = 0
    associated: int = 0
    missed: int = 0
    unassociated: int = 0
    far: bool = False
    ms: float = 0.0  # the whole step
    change_net_ms: float = 0.0  # of which the change net on associated pairs the pipeline did not match


def visible_landmarks(query: Callable[[np.ndarray, np.ndarray], List[Landmark]], view: View, cfg: MapConfig
                      ) -> Tuple[List[Landmark], Optional[Visibility]]:
    """The positioned landmarks in the R*Tree box of the view's frustum and their ``Visibility``."""
    lo, hi = frustum_aabb(view.K, view.T, view.size, cfg.far_m)
    lms = [lm for lm in query(lo, hi) if lm.X is not None]
    if not lms:
        return [], None
    vis = visibility(np.array([lm.X for lm in lms]), np.array([lm.size_m for lm in lms]), view.K, view.T,
                     view.size, cfg)
    return lms, vis


def visible_ids(store: Any, view: View, cfg: MapConfig) -> Tuple[np.ndarray, Optional[Visibility]]:
    """Ids of the landmarks a view could see, straight from a ``MapStore`` (R*Tree + visibility:
    ``query.visible_ids``)."""
    from .query import visible_ids as query

    return query(store, view, cfg)


def _to_hidden(vis_idx: np.ndarray, pairs: List[Tuple[int, int]], lms: List[Landmark], vis: Visibility,
               live: LiveFrame, cfg: MapConfig) -> Tuple[np.ndarray, np.ndarray, List[Tuple[int, int]]]:
    """The assignment's pairs checked by geometry alone. A detection assigned to a visible landmark that lies
    nearer the projection of another visible landmark of its category that took another detection is that
    other object's: the pair is dropped (the Hungarian matches as many pairs as it can, so in a row of bins a
    removed bin took the next bin's detection while the next took the one after it); kept when the two
    landmarks never shared a survey keyframe (fragments of one object, below). A detection assigned to a
    visible landmark that lies nearer the projection of a landmark of the same category this one occludes (``visibility``'s z-ordering: a prediction, and the nearer object may be gone)
    is that landmark's: in a row of bollards seen along the street a removed bollard "occludes" the next one,
    whose detections were all the removed one's "same" views (it stayed UNCHANGED). Nearer: the reprojection
    distance plus half the |log size ratio| (what tells two look-alikes apart; appearance and EGMNet do not),
    within ``assoc_gate``, and only between landmarks the detection can tell apart (``apart``). A visible
    landmark that never shared a survey keyframe with the occluded one may be a
    fragment of its survey track (one object, two landmarks): it keeps the detection too. Returns the landmark
    indices extended by the occluded ones, a flag per index (occluded: never *missed*), and the pairs (row into
    the extended indices, detection)."""
    occ = np.flatnonzero(vis.reason == OCCLUDED)
    hid = np.concatenate([np.zeros(len(vis_idx), bool), np.ones(len(occ), bool)])
    ext = np.concatenate([vis_idx, occ]).astype(int)
    if not pairs:
        return ext, hid, pairs
    dc, ds = centre(live.boxes), box_size(live.boxes)

    def geo(i: int, j: int) -> float:
        b = vis.boxes[i]
        e = float(np.linalg.norm(centre(b[None])[0] - dc[j]) / ds[j])
        return e + 0.5 * abs(math.log(ds[j] / max(float(box_size(b[None])[0]), 1e-6)))

    f = float(live.view.K[0, 0])

    def apart(i: int, o: int) -> bool:
        """Two landmarks a detection can tell apart: their projections farther apart than the sum of their
        projected 1-sigma position uncertainties (a detector's survey landmark from two views is often placed a
        metre off: then the nearer projection says nothing)."""
        d = float(np.linalg.norm(centre(vis.boxes[i][None])[0] - centre(vis.boxes[o][None])[0]))
        return d > sum(lms[k].sigma_m * f / max(float(vis.depth[k]), 1e-3) for k in (i, o))

    taken: set = set()
    out = []
    assigned = {int(vis_idx[r]) for r, _ in pairs}
    for r, j in pairs:
        i = int(vis_idx[r])
        best, alt = geo(i, j), None
        rival = None
        for o in vis_idx:
            if int(o) == i or int(o) not in assigned or lms[o].category != lms[i].category:
                continue
            g = geo(int(o), j)
            if g < best and g <= cfg.assoc_gate and apart(i, int(o)):
                rival = int(o)
        if rival is not None and _survey_co_seen(lms[i], lms[rival]):
            continue  # the detection is another mapped object's (which took another detection): none of i's
        for k, o in enumerate(occ):
            if k in taken or lms[o].category != lms[i].category or live.categories[j] != lms[o].category:
                continue
            if vis.depth[o] <= vis.depth[i] or iou(vis.boxes[i][None], vis.boxes[o][None])[0, 0] <= 0:
                continue  # only one this landmark may hide (behind it, overlapping it)
            g = geo(int(o), j)
            if g < best and g <= cfg.assoc_gate and apart(i, int(o)):
                best, alt = g, k
        if alt is None:
            out.append((r, j))
        else:
            taken.add(alt)
            out.append((len(vis_idx) + alt, j))
            if not _survey_co_seen(lms[i], lms[occ[alt]]):
                out.append((r, j))  # not two objects in the survey (a fragment of the other's track): both
    return ext, hid, out


def _survey_co_seen(a: Landmark, b: Landmark) -> bool:
    """Two landmarks with boxes in one survey keyframe: the survey saw two objects there."""
    return bool({o.stamp_ns for o in a.observations if o.source == "map"}
                & {o.stamp_ns for o in b.observations if o.source == "map"})


def _aspect(boxes: np.ndarray) -> np.ndarray:
    """(N,) height / width of xyxy boxes."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.maximum(b[:, 3] - b[:, 1], 1.0) / np.maximum(b[:, 2] - b[:, 0], 1.0)


class Observer:
    """Evidence of one drive, kept in memory until the drive is written (one transaction)."""

    def __init__(self, cfg: MapConfig, query: Callable[[np.ndarray, np.ndarray], List[Landmark]],
                 live_max_gap: int = 10) -> None:
        self.cfg = cfg
        self.query = query  # landmarks whose R*Tree box meets [lo, hi] (with their survey observations)
        self.evidence: Dict[int, Counts] = {}
        self.observations: Dict[int, List[Observation]] = {}
        self.stamps: Dict[int, Tuple[int, int]] = {}
        self.landmarks: Dict[int, Landmark] = {}
        self.tracker = Tracker(cfg, max_gap=live_max_gap)
        self.frames = 0
        self.rays: Optional[List[RayLandmark]] = None  # tentative survey landmarks, read at the first frame
        # per positioned landmark its "changed" observations of this drive: [observation, the frame's
        # projection matrix, moved to missed, its change log-odds or None]
        self.changed_views: Dict[int, List[list]] = {}
        self.moved_views = 0
        # per positioned survey landmark its "same" views of this drive: [observation, view, detection, the
        # landmark was certain to be missed in that frame without it, its change log-odds or None]
        # (``update.settle_same``)
        self.same_views: Dict[int, List[list]] = {}
        self.same_view_rows = 0  # rows of same_views in all (MAX_SAME_VIEW_ROWS)
        self.same_views_unkept = 0  # same views not kept for settle_same: the budget was spent
        self.moved_stamps: Dict[int, set] = {}  # per landmark the frames of its moved views (update._candidates)
        # per landmark every frame of this drive where a live detection was associated to it; unlike
        # ``observations`` a live session's batches never reset it (update._candidates: seen beside)
        self.drive_stamps: Dict[int, set] = {}
        self.withdrawn: List[Tuple[int, Observation]] = []  # moved views a live session already handed on
        self._ki: Optional[np.ndarray] = None
        # per live detection (stamp, index) a tentative landmark's ray took as "same": [landmark id, the
        # observation, the ray would have been "missed" in that frame without it] (``settle_ray``)
        self.ray_claims: Dict[Tuple[int, int], list] = {}
        self.ray_tracker = Tracker(cfg, max_gap=live_max_gap)  # the claimed detections' tracks
        self.ray_withdrawn = 0

    def _ray_set(self, view: View) -> RaySet:
        """The tentative survey landmarks as rays. ``query.tentative_near(lo, hi)`` gives those whose
        indexed ray extent meets this frame's search box (``rays.search_box``) and were not given before
        (each is added once, and then checked in every later frame); without it ``query.tentative()``
        gives them all at the first frame. Both give (landmarks with their survey observations,
        {stamp: (size, K, T)} of the keyframes, size prior); none without either."""
        near = getattr(self.query, "tentative_near", None)
        if near is not None:
            lms, keyframes, prior = near(*search_box(view.K, view.T, view.size, self.cfg), self.cfg.far_m)
            if lms or self.rays is None:
                self.rays = (self.rays or []) + [r for r in (ray_landmark(lm, keyframes, prior, self.cfg)
                                                             for lm in lms) if r is not None]
                self._rays = RaySet(self.rays)
        elif self.rays is None:
            self.rays = []
            get = getattr(self.query, "tentative", None)
            if get is not None:
                lms, keyframes, prior = get()
                self.rays = [r for r in (ray_landmark(lm, keyframes, prior, self.cfg) for lm in lms) if r is not None]
            self._rays = RaySet(self.rays)
        return self._rays

    def _count(self, lid: int, kind: str, stamp: int, obs: Optional[Observation] = None,
               logodds: Optional[float] = None) -> None:
        c = self.evidence.setdefault(lid, Counts())
        setattr(c, kind, getattr(c, kind) + 1)
        if logodds is not None:  # a view of the landmark's category the change net scored
            c.scored += 1
            c.logodds += logodds
        a, b = self.stamps.get(lid, (stamp, stamp))
        self.stamps[lid] = (min(a, stamp), max(b, stamp))
        if obs is not None:
            self.observations.setdefault(lid, []).append(obs)
            if obs.source == "drive":
                self.drive_stamps.setdefault(lid, set()).add(int(obs.stamp_ns))

    def step(self, live: LiveFrame) -> FrameStats:
        """Fold one live frame into the drive's evidence."""
        import time

        t0 = time.perf_counter()
        cfg, v = self.cfg, live.view
        st = FrameStats()
        lms, vis = visible_landmarks(self.query, v, cfg)
        for lm in lms:
            self.landmarks.setdefault(lm.id, lm)
        st.far = not lms
        m = len(live.boxes)
        vis_idx: np.ndarray = np.zeros(0, int)
        pairs: List[Tuple[int, int]] = []
        self._ki = None  # this frame's _kf_index of the visible landmarks (_costs)
        if lms:
            vis_idx = np.flatnonzero(vis.visible)
            st.visible = len(vis_idx)
            if len(vis_idx) and m:
                C = self._costs([lms[i] for i in vis_idx], vis.boxes[vis_idx], live)
                from scipy.optimize import linear_sum_assignment

                rows, cols = linear_sum_assignment(C)
                pairs = [(int(r), int(c)) for r, c in zip(rows, cols) if C[r, c] < _INF]
                n_vis = len(vis_idx)
                vis_idx, hid, pairs = _to_hidden(vis_idx, pairs, lms, vis, live, cfg)
                self._p = np.vstack([self._p, np.zeros((len(vis_idx) - n_vis, m))])  # no EGMNet term for those
        used = {c for _, c in pairs}
        hid = np.arange(len(vis_idx)) >= st.visible  # occluded landmarks ``_to_hidden`` added: never missed
        self._certain = np.ones(len(vis_idx), bool)
        if len(vis_idx):  # a landmark placed less well than a box size here cannot be "missed"
            sig = np.array([lms[i].sigma_m for i in vis_idx]) * v.K[0, 0] / np.maximum(vis.depth[vis_idx], 1e-3)
            self._certain = sig <= cfg.assoc_gate * box_size(vis.boxes[vis_idx])
            # hidden by a detected object in front (a landmark's box in ``visibility`` may be too small: a
            # car is a front-facing box there)
            self._certain &= ~covered_by(vis.boxes[vis_idx], live.boxes, cfg)
            self._certain &= ~hid
        self._evidence([lms[i] for i in vis_idx], pairs, live, st)
        owners: List[Optional[np.ndarray]] = [None] * m
        for r, c in pairs:
            owners[c] = lms[vis_idx[r]].X
        explained = self._ray_evidence(lms, live, owners)
        used |= explained
        claimed = [j for j in sorted(explained) if (int(v.stamp_ns), j) in self.ray_claims]
        if claimed:  # tracked on their own: at the end their track decides whether they were the ray's object
            self.ray_tracker.add(View(v.stamp_ns, v.K, v.T, v.size, self.frames), [
                Detection(live.boxes[j], live.categories[j], float(live.scores[j]),
                          None if live.emb is None else live.emb[j], j) for j in claimed])
        left = [j for j in range(m) if j not in used]
        st.unassociated = len(left)
        if left:
            dets = [Detection(live.boxes[j], live.categories[j], float(live.scores[j]),
                              None if live.emb is None else live.emb[j], j) for j in left]
            self.tracker.add(View(v.stamp_ns, v.K, v.T, v.size, self.frames), dets)
        self.frames += 1
        st.ms = (time.perf_counter() - t0) * 1000
        return st

    def _check_place(self, lid: int) -> None:
        """"Changed" evidence that another object gave: when a landmark's changed views of this drive so far
        (two or more; the last ``_PLACE_VIEWS``) triangulate, with at least ``min_parallax_deg`` and a median
        reprojection error within ``track_gate`` box sizes (one object), farther from it than the explain
        radius (``explain_radius_m`` or 0.75 of its larger size), they were a neighbour seen where the
        landmark is expected and is not: they become *missed* views and leave its observations (a removed
        sign next to a billboard collected the billboard as "another category" and was CHANGED, and each
        further drive added more of the billboard). Checked after every frame that gave the landmark a
        changed view, so a live session and ``map update`` decide alike; views moved are never moved back."""
        lm, rows = self.landmarks.get(lid), self.changed_views.get(lid, [])
        if lm is None or lm.X is None or len(rows) < 2:
            return
        Ps = [r[1] for r in rows]
        X = triangulate(np.array([centre(np.array(r[0].box)) for r in rows]), Ps)
        if X is None:
            return
        cams = np.array([-np.linalg.solve(P[:, :3], P[:, 3]) for P in Ps])
        radius = max(self.cfg.explain_radius_m, 0.75 * float(np.max(lm.size_m)))
        if parallax_deg(X, cams) < self.cfg.min_parallax_deg or np.linalg.norm(X - lm.X) <= radius:
            return
        boxes = np.array([r[0].box for r in rows])
        uv = np.array([(P @ np.append(X, 1.0))[:2] / (P @ np.append(X, 1.0))[2] for P in Ps])
        if np.median(np.linalg.norm(uv - centre(boxes), axis=1) / box_size(boxes)) > self.cfg.track_gate:
            return  # the views are not one object elsewhere (a mix, or the landmark's own replacement)
        todo = [r for r in rows if not r[2]]
        held = {id(o) for o in self.observations.get(lid, [])}
        self.withdrawn += [(lid, r[0]) for r in todo if id(r[0]) not in held]  # written by an earlier batch
        gone = {id(r[0]) for r in todo}
        if lid in self.observations:
            self.observations[lid] = [o for o in self.observations[lid] if id(o) not in gone]
        c = self.evidence.setdefault(lid, Counts())
        c.changed -= len(todo)  # a live session may have written them in an earlier batch: the sum corrects
        c.missed += len(todo)
        for r in todo:  # and their change scores leave the landmark's with them
            _unscore(c, r[3])
        for r in todo:
            r[2] = True
            self.moved_stamps.setdefault(lid, set()).add(r[0].stamp_ns)
        self.moved_views += len(todo)

    def _logodds(self, lm: Landmark, o: Observation, live: LiveFrame) -> Optional[float]:
        """A drive view's clipped change log-odds when it counts for ``evidence.score_change``: of the
        landmark's category, scored by the change net with a probability in [0, 1]; else None."""
        if o.change_distance is None or o.category != lm.category or not live.score_is_probability:
            return None
        if not 0.0 <= o.change_distance <= 1.0:  # NaN too: a score that is no probability counts no view
            return None
        return view_logodds(o.change_distance, self.cfg.logodds_clip)

    def _ray_evidence(self, lms: List[Landmark], live: LiveFrame, owners: List[Optional[np.ndarray]]) -> set:
        """Evidence for the tentative survey landmarks (rays.RaySet: every ray in view at once); the
        detections they explain. ``owners``: per detection the position of the landmark it was associated
        with, or None."""
        rays = self._ray_set(live.view)
        if not len(rays):
            return set()
        v, stamp = live.view, live.view.stamp_ns
        occ = (np.array([lm.X for lm in lms]).reshape(-1, 3), np.array([lm.size_m for lm in lms]).reshape(-1, 2))
        explained = set()
        ev = rays.evidence(live.boxes, live.categories, v.K, v.T, v.size, occ, self.cfg, owners)
        same = np.array([k for k, kind, _ in ev if kind == "same" and rays.map_views[k] >= self.cfg.ray_min_views_missed],
                        int)
        would_miss = set(rays._missed(same, live.boxes, v.K, v.T, v.size, occ, self.cfg)) if len(same) else set()
        for k, kind, j in ev:
            ray = rays.rays[k]
            if kind == "same":
                explained.add(j)
                o = Observation("drive", stamp, tuple(float(x) for x in live.boxes[j]), live.categories[j],
                                float(live.scores[j]), "same")
                self._count(ray.lm.id, "same", stamp, o)
                if owners[j] is None:  # a free detection: its candidate track decides (update.settle_rays)
                    self.ray_claims.setdefault((int(stamp), int(j)), []).append([ray.lm, o, k in would_miss])
            elif kind == "missed":
                self._count(ray.lm.id, "missed", stamp)
        return explained

    def withdraw_ray_view(self, lid: int, o: Observation, missed: bool) -> None:
        """A ray's "same" view that was another object (its candidate track is not the tentative landmark's
        object: ``update.settle_rays``): it leaves the landmark's observations and counts, as *missed* when
        the ray's missed test held in that frame without it (``withdraw_same_view``)."""
        self.withdraw_same_view(lid, o, missed)
        self.ray_withdrawn += 1

    def _keep_same_view(self, lid: int, o: Observation, live: LiveFrame, c: int, certain: bool,
                        lo: Optional[float]) -> None:
        """A positioned survey landmark's same view, kept for ``update.settle_same`` (the latest
        ``_SAME_VIEWS`` per landmark, ``MAX_SAME_VIEW_ROWS`` in all)."""
        rows = self.same_views.setdefault(lid, [])
        if len(rows) < _SAME_VIEWS and self.same_view_rows >= MAX_SAME_VIEW_ROWS:
            self.same_views_unkept += 1
            return
        v = live.view
        emb = None if live.emb is None else np.asarray(live.emb[c], np.float32).copy()
        rows.append([o, View(v.stamp_ns, v.K.copy(), v.T.copy(), v.size, self.frames),  # no frame's arrays kept
                     Detection(live.boxes[c].copy(), live.categories[c], float(live.scores[c]), emb, c), certain, lo])
        if len(rows) > _SAME_VIEWS:
            del rows[:-_SAME_VIEWS]  # bounded per landmark on a long live drive
        else:
            self.same_view_rows += 1

    def forget(self, observations: Dict[int, List[Observation]]) -> None:
        """A batch of evidence that will never reach the store (a live session's dropped batch): its views
        leave what the end of the drive would withdraw or move (``same_views``, ``changed_views``), so
        no withdrawal subtracts counts the store never got."""
        for lid, held in observations.items():
            gone = {id(o) for o in held}
            for table in (self.same_views, self.changed_views):
                rows = table.get(lid)
                if rows:
                    keep = [r for r in rows if id(r[0]) not in gone]
                    if table is self.same_views:
                        self.same_view_rows -= len(rows) - len(keep)
                    table[lid] = keep

    def withdraw_same_view(self, lid: int, o: Observation, missed: bool, logodds: Optional[float] = None) -> None:
        """A "same" view that was another object (``update.settle_rays``, ``update.settle_same``): it leaves the
        landmark's observations and counts (its change log-odds ``logodds`` too, when it was scored), as
        *missed* when ``missed``. A live session's earlier batch may have written it (``withdrawn``; the
        counts are deltas summed with the drive's row)."""
        held = self.observations.get(lid, [])
        if any(x is o for x in held):
            self.observations[lid] = [x for x in held if x is not o]
        else:
            self.withdrawn.append((lid, o))
        c = self.evidence.setdefault(lid, Counts())
        c.same -= 1
        c.missed += int(missed)
        _unscore(c, logodds)  # another object's score is no evidence of this landmark's change

    def _kf_index(self, lms: List[Landmark], live: LiveFrame) -> np.ndarray:
        """Per landmark, the index of its own box among the nearest keyframe's detections (-1: none)."""
        out = np.full(len(lms), -1, int)
        if live.kf_stamp_ns is None or not len(live.kf_boxes):
            return out
        for a, lm in enumerate(lms):
            boxes = [o.box for o in lm.observations if o.source == "map" and o.stamp_ns == live.kf_stamp_ns]
            if boxes:
                ov = iou(np.array(boxes[:1]), live.kf_boxes)[0]
                if ov.max() >= 0.5:
                    out[a] = int(ov.argmax())
        return out

    def _pair_kf_index(self, vis_lms: List[Landmark], pairs: List[Tuple[int, int]], live: LiveFrame) -> np.ndarray:
        """``_kf_index`` of the paired landmarks: from this frame's ``_costs`` when it computed it for all."""
        rows = [r for r, _ in pairs]
        if self._ki is not None and len(self._ki) == len(vis_lms):
            return self._ki[rows]
        return self._kf_index([vis_lms[r] for r in rows], live)

    def _costs(self, lms: List[Landmark], proj: np.ndarray, live: LiveFrame) -> np.ndarray:
        cfg = self.cfg
        dc = centre(live.boxes)  # (m, 2)
        ds = box_size(live.boxes)  # (m,)
        e = np.linalg.norm(centre(proj)[:, None, :] - dc[None], axis=2) / ds[None]
        logs = np.abs(np.log(ds[None] / box_size(proj)[:, None]))
        cats = np.array([[0.0 if lm.category == c else cfg.category_mismatch_cost for c in live.categories]
                         for lm in lms])
        C = e + 0.5 * logs + cats
        if live.emb is not None:
            E = np.array([lm.emb if lm.emb is not None and len(lm.emb) == live.emb.shape[1]
                          else np.zeros(live.emb.shape[1]) for lm in lms])
            cos = np.where(np.linalg.norm(E, axis=1, keepdims=True) > 0, E @ live.emb.T, 1.0)
            C += cfg.appearance_weight * (1.0 - cos)
        p = np.zeros_like(C)
        if live.P is not None:
            ki = self._ki = self._kf_index(lms, live)
            ok = ki >= 0
            p[ok] = live.P[ki[ok]]
        C += cfg.egmnet_weight * (1.0 - p)
        # the reprojection gate; a pair EGMNet matches (p > 0.5) against the landmark's own keyframe box
        # may be up to three gates off (a landmark placed less well)
        gate = np.where(p > 0.5, 3 * cfg.assoc_gate, cfg.assoc_gate)
        C[(e > gate) | (logs > _MAX_LOG_SIZE)] = _INF
        # another category must at least have the landmark's shape (a street light's tall box is no car)
        aspect = np.abs(np.log(_aspect(live.boxes)[None] / _aspect(proj)[:, None]))
        C[(cats > 0) & (aspect > math.log(cfg.mismatch_aspect_gate))] = _INF
        self._p = p
        return C

    def _evidence(self, vis_lms: List[Landmark], pairs: List[Tuple[int, int]], live: LiveFrame,
                  st: FrameStats) -> None:
        stamp = live.view.stamp_ns
        dist: Dict[int, float] = {}
        if pairs and self.cfg.use_change_net and live.change_distance is not None:
            ki = self._pair_kf_index(vis_lms, pairs, live)
            todo = []
            for k, (_, c) in enumerate(pairs):
                if ki[k] < 0:
                    continue
                known = live.known_scores.get((int(ki[k]), c))
                if known is None:
                    todo.append((k, int(ki[k]), c))
                else:
                    dist[k] = known
            if todo:
                import time

                t0 = time.perf_counter()
                d = live.change_distance([t[1] for t in todo], [t[2] for t in todo])
                st.change_net_ms = (time.perf_counter() - t0) * 1000
                dist.update({t[0]: float(x) for t, x in zip(todo, d)})
        seen = set()
        threshold = max(live.change_threshold, self.cfg.change_score_min)
        for k, (r, c) in enumerate(pairs):
            lm = vis_lms[r]
            seen.add(r)
            d = dist.get(k)
            changed = live.categories[c] != lm.category or (d is not None and d > threshold)
            kind = "changed" if changed else "same"
            o = Observation("drive", stamp, tuple(float(x) for x in live.boxes[c]), live.categories[c],
                            float(live.scores[c]), kind, float(self._p[r, c]), d)
            lo = self._logodds(lm, o, live)
            self._count(lm.id, kind, stamp, o, lo)
            if not changed and lm.X is not None and lm.origin == "map":  # its place is settled at the end
                self._keep_same_view(lm.id, o, live, c, bool(self._certain[r]), lo)
            if changed and lm.X is not None:
                rows = self.changed_views.setdefault(lm.id, [])
                rows.append([o, projection_matrix(live.view.K, live.view.T), False, lo])
                del rows[:-_PLACE_VIEWS]  # bounded per landmark on a long live drive
                self._check_place(lm.id)
        st.associated = len(pairs)
        for r, lm in enumerate(vis_lms):
            if r not in seen and self._certain[r]:
                self._count(lm.id, "missed", stamp)
                st.missed += 1
