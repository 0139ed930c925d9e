"""``objcd map update``: drives folded into a map store, one transaction per drive.

Per drive bag: its fingerprint (sha256 of the storage files) is looked up first: a
drive already in the store changes nothing. Each live frame goes through the
``ChangePipeline`` (detections, EGMNet against the nearest survey keyframe) and the
``Observer`` (visibility, association, evidence, candidates); nothing is written
while the drive is read. Then, in one ``BEGIN IMMEDIATE`` transaction: the drive row,
evidence and observations per landmark, candidate new objects (APPEARED where the
survey should have seen them), each touched landmark's status re-decided from its
evidence summed over all drives, and an event per status change. A drive that saw
no landmark and found nothing new (far from the map) is counted, reported, and the
store is left unchanged.
"""
from __future__ import annotations

import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np

from . import seams
from .config import MapConfig
from .encodings import from_store
from .evidence import Counts, Landmark, Observation, vote
from .observe import LiveFrame, Observer
from .schema import MAX_SURVEY_OBS
from .store import MapStore, open_store
from .tracks import Detection, Track, Tracker, View, fit
from .geometry import box_size, centre, metric_size, project
from .visibility import VISIBLE, covered_by, visibility


@dataclass
class DriveSummary:
    bag: str
    outcome: str = ""  # written | already in the map | far from the map | nothing to add
    frames_read: int = 0
    processed: int = 0
    skipped: Counter = field(default_factory=Counter)
    far_frames: int = 0
    visible: int = 0
    associated: int = 0
    missed: int = 0
    unassociated: int = 0
    candidates: Counter = field(default_factory=Counter)
    evidence: Counts = field(default_factory=Counts)
    landmarks_touched: int = 0
    events: Counter = field(default_factory=Counter)
    map_ms: List[float] = field(default_factory=list)
    problems: List[str] = field(default_factory=list)

    def format(self) -> str:
        ms = f"{np.mean(self.map_ms):.1f} ms/frame (p50 {np.median(self.map_ms):.1f})" if self.map_ms else "-"
        sk = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "none"
        cand = ", ".join(f"{k} {v}" for k, v in sorted(self.candidates.items())) or "none"
        ev = ", ".join(f"{k} {v}" for k, v in sorted(self.events.items())) or "none"
        lines = [f"drive {self.bag}: {self.outcome}",
                 f"  frames read {self.frames_read}: processed {self.processed}, skipped "
                 f"{sum(self.skipped.values())} ({sk}); far from every landmark {self.far_frames}",
                 f"  landmark views: visible {self.visible}, associated {self.associated}, missed {self.missed}; "
                 f"unassociated detections {self.unassociated}",
                 f"  evidence: {self.evidence.as_dict()}; landmarks touched {self.landmarks_touched}",
                 f"  candidate new objects: {cand}",
                 f"  status changes: {ev}",
                 f"  mapping step {ms}"]
        return "\n".join(lines + [f"  problem: {p}" for p in self.problems])


def _scores(ch: Any) -> Any:
    """The pipeline's change score per matched pair (what change_threshold is compared with)."""
    scores = getattr(ch, "change_scores", None)
    return ch.distances if scores is None else scores


def live_frame(frame: Any, res: Any, live_view: Any, pipe: Any) -> LiveFrame:
    """The map's view of one pipeline result."""
    ch = res.change
    n, m = len(ch.keyframe), len(ch.live)
    P = ch.extras.get("P")
    if P is None or np.shape(P) != (n, m):
        P = np.zeros((n, m))
        for (i, j), c in zip(ch.matches, ch.match_confidence):
            P[int(i), int(j)] = float(c)
    kf = pipe.store.get(res.keyframe.keyframe_id)
    model = pipe.model

    def dist(ki: List[int], li: List[int]) -> np.ndarray:
        return seams.change_distances(model, kf.encoded, ki, live_view, li)

    return LiveFrame(View(frame.stamp_ns, frame.K, frame.pose, frame.size), ch.live.boxes,
                     [ch.live.name(i) for i in range(m)], ch.live.scores, seams.embeddings(live_view),
                     res.keyframe.stamp_ns, ch.keyframe.boxes, np.asarray(P, np.float64),
                     dist if kf is not None else None, float(pipe.settings.change_threshold),
                     {(int(i), int(j)): float(d) for (i, j), d in zip(ch.matches, _scores(ch))},
                     str(getattr(model.cfg, "change_score", "probability")) == "probability")


class LandmarkCache:
    """Landmarks read from the store by R*Tree box, each once per drive (with survey observations); the
    tentative survey landmarks by their ray boxes (``tentative_near``), each once per drive."""

    def __init__(self, store: MapStore) -> None:
        self.store = store
        self.by_id: Dict[int, Landmark] = {}
        self._rays: Optional[Tuple[Dict[int, tuple], Dict[str, float], bool]] = None
        self._tentative_seen: set = set()

    def __call__(self, lo: np.ndarray, hi: np.ndarray) -> List[Landmark]:
        ids = self.store.ids_in_box(lo, hi)
        new = [i for i in ids if i not in self.by_id]
        if new:
            for lm in self.store.landmarks(new, with_survey_obs=True):
                self.by_id[lm.id] = lm
        return [self.by_id[i] for i in ids if i in self.by_id]

    def tentative(self) -> Tuple[List[Landmark], Dict[int, tuple], Dict[str, float]]:
        """What the observer's rays need (``tentative_survey``), all of them."""
        return tentative_survey(self.store)

    def tentative_near(self, lo: np.ndarray, hi: np.ndarray, far_m: float
                       ) -> Tuple[List[Landmark], Dict[int, tuple], Dict[str, float]]:
        """The tentative survey landmarks whose ray box meets [lo, hi] (a frame's ``rays.search_box``)
        and were not given before, with the keyframes and size prior (read once per drive). A store whose
        ray boxes span less than ``far_m`` (``MapStore.tentative_depth``) gives all of them at once."""
        if self._rays is None:
            _lms, keyframes, prior = tentative_survey(self.store, [])
            self._rays = (keyframes, prior, self.store.tentative_depth() >= far_m)
        keyframes, prior, indexed = self._rays
        if not indexed and self._tentative_seen:
            return [], keyframes, prior  # all of them were given at the first frame
        ids = self.store.tentative_ids_in_box(lo, hi) if indexed else self.store.tentative_ids()
        new = [i for i in ids if i not in self._tentative_seen]
        self._tentative_seen.update(new)
        return (self.store.landmarks(new, with_survey_obs=True) if new else []), keyframes, prior


def tentative_ids(store: MapStore) -> List[int]:
    """Ids of the tentative survey landmarks (no position: not in the R*Tree)."""
    return store.tentative_ids()


def tentative_survey(store: MapStore, ids: Optional[List[int]] = None
                     ) -> Tuple[List[Landmark], Dict[int, tuple], Dict[str, float]]:
    """The tentative survey landmarks (``ids``, all when None; with survey observations), the keyframes
    by stamp ((h, w), K, T) and the category size prior: what the observer's rays need (rays.py)."""
    from .rays import size_prior

    ids = tentative_ids(store) if ids is None else ids
    rows = store.con.execute("SELECT category, width_m, height_m FROM landmarks WHERE origin = 'map' AND"
                             " x IS NOT NULL").fetchall()
    prior = size_prior([Landmark(c, np.zeros(3), np.array([w, h], np.float64)) for c, w, h in rows])
    keyframes = {s: (size, K, T) for s, _f, size, K, T in store.keyframes()}
    return store.landmarks(ids, with_survey_obs=True) if ids else [], keyframes, prior


def survey_views(X: np.ndarray, size_m: np.ndarray, keyframes: List[tuple], occluders: List[Landmark],
                 cfg: MapConfig, detections: Optional[Any] = None) -> int:
    """Survey keyframes that could have seen an object at X (survey landmarks as occluders; with
    ``detections``, per keyframe stamp its detected boxes, a keyframe where a detected object in front
    covers the place does not count: ``visibility.covered_by``, as for a live *missed* view)."""
    pts = np.vstack([X[None]] + [o.X[None] for o in occluders if o.X is not None])
    sz = np.vstack([size_m[None]] + [o.size_m[None] for o in occluders if o.X is not None])
    n = 0
    for stamp, _f, size, K, T in keyframes:
        vis = visibility(pts, sz, K, T, size, cfg)
        if vis.reason[0] == VISIBLE:
            by = (detections or {}).get(stamp)
            n += int(by is None or not covered_by(vis.boxes[:1], by, cfg)[0])
    return n


class SurveyBoxes:
    """Per survey keyframe stamp its detected boxes (the survey observations), (n, 4), or None: read
    from the store by stamp when first asked (the stamp index), so a drive reads only the keyframes a
    candidate's place is visible from, not every survey observation of the store; at most
    ``MAX_SURVEY_OBS`` per keyframe (a hostile store's rows are not read whole)."""

    def __init__(self, store: MapStore) -> None:
        self.store = store
        self._by_stamp: Dict[int, Optional[np.ndarray]] = {}

    def get(self, stamp: int) -> Optional[np.ndarray]:
        stamp = int(stamp)
        if stamp not in self._by_stamp:
            rows = self.store.con.execute("SELECT x1, y1, x2, y2 FROM observations WHERE source = 'map' AND"
                                          " stamp_ns = ? ORDER BY id LIMIT ?", (stamp, MAX_SURVEY_OBS)).fetchall()
            self._by_stamp[stamp] = np.array(rows, np.float64).reshape(-1, 4) if rows else None
        return self._by_stamp[stamp]


def survey_boxes(store: MapStore) -> SurveyBoxes:
    """The survey's detections per keyframe stamp (``SurveyBoxes``: ``.get(stamp)``, read lazily)."""
    return SurveyBoxes(store)


def survey_detection_near(X: np.ndarray, size_m: np.ndarray, category: str, store: MapStore,
                          keyframes: List[tuple], cfg: MapConfig) -> bool:
    """Some survey keyframe that should see an object at X has a same-category detection there (within
    two tracking gates, of the expected size): the survey saw something there, though it may not have
    triangulated it (a tentative landmark)."""
    return bool(survey_detections_near(X, size_m, category, store, keyframes, cfg))


def survey_detections_near(X: np.ndarray, size_m: np.ndarray, category: str, store: MapStore,
                           keyframes: List[tuple], cfg: MapConfig) -> List[int]:
    """Ids of the survey landmarks owning a same-category detection where a survey keyframe that should
    see an object at X would see it (within two tracking gates, of the expected size), nearest first."""
    out: Dict[int, float] = {}
    for stamp, _f, size, K, T in keyframes:
        vis = visibility(X[None], size_m[None], K, T, size, cfg)
        if vis.reason[0] != VISIBLE:
            continue
        rows = store.con.execute("SELECT landmark_id, x1, y1, x2, y2 FROM observations WHERE source = 'map' AND"
                                 " stamp_ns = ? AND category = ?", (stamp, category)).fetchall()
        if rows:
            b = np.array([r[1:] for r in rows], np.float64)
            bs, ps = box_size(b), float(box_size(vis.boxes[0]))
            e = np.linalg.norm(centre(b) - centre(vis.boxes[0]), axis=1) / bs
            for (lid, *_), ek, ok in zip(rows, e, np.abs(np.log(bs / ps)) <= np.log(cfg.size_ratio_gate)):
                if ok and ek <= 2 * cfg.track_gate:
                    out[int(lid)] = min(out.get(int(lid), math.inf), float(ek))
    return sorted(out, key=out.get)


def overlaps(t: Track, lm: Landmark) -> bool:
    """A candidate and a landmark that cannot be two objects: their centres closer on the ground (x, y of
    the map frame; partial views move a box centre up or down) than 0.75 of the wider of the two, or
    than twice their combined 1-sigma position uncertainty."""
    sig = math.hypot(t.sigma_m, lm.sigma_m)
    d = ground_distance(lm.X, t.X)
    w = max(float(t.size_m[0]), float(lm.size_m[0]))
    return d <= max(0.75 * w, 2 * sig if math.isfinite(sig) else 0.0)


def same_object(t: Track, lm: Landmark, keyframes: Dict[int, tuple], cfg: MapConfig) -> bool:
    """The candidate's live views and the survey landmark's keyframe boxes are one object: triangulated
    together, at least half of the keyframe boxes and the median live view reproject within
    ``track_gate`` box sizes, and the median metric sizes of the two agree within ``size_ratio_gate``.
    A metric radius cannot tell a new cone 1.2 m beside a surveyed one (or a landmark the survey placed
    a metre off in a row of look-alikes) from the surveyed one itself; the survey's own boxes can."""
    views: List[View] = []
    dets: List[Detection] = []
    for o in lm.observations:
        kf = keyframes.get(o.stamp_ns)
        if o.source == "map" and kf is not None:
            views.append(View(o.stamp_ns, kf[1], kf[2], kf[0]))
            dets.append(Detection(np.asarray(o.box, np.float64), o.category))
    n = len(views)
    if not n:
        return False
    X, errs, _ = fit(views + list(t.views), dets + list(t.dets), cfg)
    if X is None:
        return False
    if np.mean(errs[:n] <= cfg.track_gate) < 0.5 or np.median(errs[n:]) > cfg.track_gate:
        return False
    sizes = [np.sqrt(np.prod(metric_size(d.box, project(X[None], v.K, v.T)[1][0], v.K)))
             for v, d in zip(views + list(t.views), dets + list(t.dets))]
    a, b = float(np.median(sizes[:n])), float(np.median(sizes[n:]))
    return max(a, b) <= cfg.size_ratio_gate * max(min(a, b), 1e-9)


def explain_radius(size_m: np.ndarray, cfg: MapConfig) -> float:
    return max(cfg.explain_radius_m, 0.75 * float(np.max(size_m)))


def ground_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance of two map-frame points on the ground (x, y): objects stand on the street, and a box
    centre's height is the object's (a bollard where a street light stood) or its visible part's."""
    return float(np.linalg.norm((np.asarray(a, np.float64) - np.asarray(b, np.float64))[:2]))


def replace_radius(a: np.ndarray, b: np.ndarray, cfg: MapConfig) -> float:
    """How near (on the ground) an object of another category must be to a survey landmark to have
    replaced it: the explain radius of the smaller of the two (a pedestrian beside a street light did
    not replace it)."""
    return min(explain_radius(a, cfg), explain_radius(b, cfg))


def co_seen(stamps: set, seen: Dict[int, set], share: float = 0.5) -> Callable[[int], bool]:
    """Landmark id -> True when that landmark had a detection of its own in at least ``share`` of the
    frames ``stamps`` of a candidate: two objects seen side by side, not one object twice."""
    return lambda lid: len(stamps & seen.get(lid, set())) >= share * max(1, len(stamps))


def seen_again(t: Track, lm: Landmark) -> Landmark:
    """An earlier drive's new object found again by a candidate (off its projection, so its views were
    missed, not associated): the candidate's views are *same* evidence for it (else a new object whose
    position is a metre off is missed by every later drive and decided transient)."""
    obs = [Observation("drive", v.stamp_ns, tuple(float(x) for x in d.box), d.category, d.score, "same")
           for v, d in zip(t.views, t.dets)]
    return Landmark(lm.category, lm.X, lm.size_m, origin="drive", id=lm.id, counts=Counts(same=len(obs)),
                    observations=obs)


def _new_landmark(t: Track, store: MapStore, keyframes: List[tuple], cfg: MapConfig, summ: DriveSummary,
                  seen: Optional[Dict[int, set]] = None, boxes: Optional[SurveyBoxes] = None
                  ) -> Optional[Landmark]:
    """A triangulated candidate: None when a survey landmark or survey detection explains it, else a
    drive-born landmark. ``seen``: per landmark the stamps of this drive where it was associated; a
    landmark seen beside the candidate in its frames is another object and explains nothing; ``boxes``:
    the survey's detections per keyframe (``survey_boxes``)."""
    distinct = co_seen({v.stamp_ns for v in t.views}, seen or {})
    rad = explain_radius(t.size_m, cfg)
    r = np.full(3, rad)
    near = [lm for lm in store.landmarks(store.ids_in_box(t.X - r - 5, t.X + r + 5), with_survey_obs=True)
            if lm.X is not None]
    # nearest first: a survey landmark of the category anywhere in the query box when the two cannot be two
    # objects (overlaps: also one seen beside it, the detector's second box on one car), or when its keyframe
    # boxes are the candidate's object (same_object; not for one seen beside it: along the street the survey's
    # views cannot tell a cone from the next in the row); a drive-born one (an earlier drive's new object)
    # within twice the radius (a big object's split tracks triangulate metres apart: merge_split); a survey
    # landmark of another category within the replace radius on the ground: a replacement. Distance rules
    # leave out the landmarks seen beside the candidate (co_seen)
    close = sorted((float(np.linalg.norm(lm.X - t.X)), k) for k, lm in enumerate(near)
                   if lm.category == t.category and (lm.origin == "map" or not distinct(lm.id) and np.linalg.norm(
                       lm.X - t.X) <= 2 * max(rad, explain_radius(lm.size_m, cfg)))
                   or lm.origin == "map" and lm.category != t.category and not distinct(lm.id)
                   and ground_distance(lm.X, t.X) <= replace_radius(t.size_m, lm.size_m, cfg))
    kf = {stamp: (size, K, T) for stamp, _f, size, K, T in keyframes}
    for dist, k in close:  # nearest first: the same object again, or one that replaced a survey landmark
        lm = near[k]
        if lm.category == t.category:
            if lm.origin == "drive":
                summ.candidates["explained by a survey landmark"] += 1
                return seen_again(t, lm)
            if overlaps(t, lm) or not distinct(lm.id) and same_object(t, lm, kf, cfg):
                summ.candidates["explained by a survey landmark"] += 1
                return None
            continue  # a look-alike beside it (its survey boxes are elsewhere)
        # another object where the survey had one (and that one not seen beside it)
        summ.candidates["another category at a survey landmark: changed evidence"] += 1
        obs = [Observation("drive", v.stamp_ns, tuple(float(x) for x in d.box), d.category, d.score, "changed")
               for v, d in zip(t.views, t.dets)]
        return Landmark(lm.category, lm.X, lm.size_m, origin="map", id=lm.id, counts=Counts(changed=len(obs)),
                        observations=obs)
    tested = {lm.id for lm in near if lm.category == t.category}  # a tentative one seen beside it may be the
    # object itself (its ray took the detector's other box, or a neighbour's): only same_object decides
    owners = [i for i in survey_detections_near(t.X, t.size_m, t.category, store, keyframes, cfg) if i not in tested]
    if any(same_object(t, lm, kf, cfg) for lm in store.landmarks(owners, with_survey_obs=True)):
        summ.candidates["explained by a survey detection"] += 1
        return None
    sv = survey_views(t.X, t.size_m, keyframes, near, cfg, boxes)
    summ.candidates["new, survey should have seen it" if sv >= cfg.appeared_survey_views
                    else "new, survey could not see it"] += 1
    lm = Landmark(t.category, t.X, t.size_m, t.sigma_m, t.embedding(), origin="drive", views=len(t.views),
                  survey_views=sv, centre=t.centre)
    lm.observations = [Observation("drive", v.stamp_ns, tuple(float(x) for x in d.box), d.category, d.score,
                                   "appeared") for v, d in zip(t.views, t.dets)]
    lm.counts = Counts(appeared=len(t.views))
    return lm


def at_survey_boxes(t: Track, lm: Landmark, keyframes: Dict[int, tuple], cfg: MapConfig) -> bool:
    """A triangulated candidate's own position (its live views alone) explains a tentative landmark's survey
    boxes: projected into at least half of their keyframes within ``track_gate`` box sizes of the box, and the
    box's metric size at that depth within ``size_ratio_gate`` of the candidate's. (``same_object`` fits the
    survey boxes and the live views together: with a tentative landmark's short survey baseline along the
    street that fit finds a far compromise point every view agrees with.)"""
    rows = [(o, keyframes[o.stamp_ns]) for o in lm.observations if o.source == "map" and o.stamp_ns in keyframes]
    if not rows or t.X is None:
        return False
    ok = 0
    want = float(np.sqrt(np.prod(t.size_m))) if t.size_m is not None else 0.0
    for o, (_size, K, T) in rows:
        b = np.asarray(o.box, np.float64)
        uv, z = project(np.asarray(t.X, np.float64)[None], K, T)
        if z[0] <= cfg.near_m:
            continue
        e = float(np.linalg.norm(uv[0] - centre(b)) / box_size(b))
        got = float(np.sqrt(np.prod(metric_size(b, z[0], K))))
        ok += int(e <= cfg.track_gate and (want <= 0 or max(got, want) <= cfg.size_ratio_gate * max(min(got, want), 1e-9)))
    return ok >= 0.5 * len(rows)


def settle_rays(obs: Any, tracks: List[Track], keyframes: Dict[int, tuple], cfg: MapConfig,
                summ: DriveSummary) -> List[Track]:
    """The candidate tracks left once the tentative landmarks' rays are settled. A ray's "same" test takes
    any detection of the category near the ray's image between a wide range of depths, so from the moving
    camera a look-alike further along the street, or a new object, lies on it in some frames (a removed
    street light "seen" on 36 views of a new one 30 m away: neither was found). The free detections a ray
    took are tracked on their own (``Observer.ray_claims``, ``ray_tracker``; ``tracks`` are its tracks); a
    track of at least ``appeared_min_views`` views that is not the landmark's object gives those views back
    (triangulated: its position does not explain the survey boxes, ``at_survey_boxes``; not triangulated, too
    little parallax: its views and the survey boxes do not even fit one point together, ``same_object``): they leave the landmark (*missed* where its
    ray's missed test held without them, ``Observer.withdraw_ray_view``) and the track is a candidate. A track
    that is the object, or cannot tell (too few views, not triangulated), keeps the ray's views and is no
    candidate (a tentative landmark seen on its ray explains its detections). Returns the candidates."""
    claims = getattr(obs, "ray_claims", None) or {}
    out = []
    for t in tracks:
        mine: Dict[int, list] = {}
        for v, d in zip(t.views, t.dets):
            for row in claims.get((int(v.stamp_ns), int(d.det_index)), ()):
                mine.setdefault(row[0].id, []).append(row)
        if not mine:
            out.append(t)
            continue
        judged = len(t.views) >= cfg.appeared_min_views
        kept = False
        for rows in mine.values():
            if judged and not (at_survey_boxes(t, rows[0][0], keyframes, cfg) if t.ok
                               else same_object(t, rows[0][0], keyframes, cfg)):
                for lm, o, missed in rows:
                    obs.withdraw_ray_view(lm.id, o, missed)
                summ.candidates["a ray's views of another object: given back"] += len(rows)
            else:
                kept = True
        if kept:
            summ.candidates["explained by a tentative landmark's ray"] += 1
        else:
            out.append(t)
    return out


def _median_reprojection(X: np.ndarray, views: List[Tuple[np.ndarray, np.ndarray, np.ndarray]], cfg: MapConfig
                         ) -> float:
    """Median distance, in box sizes, of the point ``X``'s projection from each (box, K, T_map_cam)'s box
    centre; a view with the point behind it (nearer than ``near_m``) counts as infinitely far."""
    errs = []
    for box, K, T in views:
        b = np.asarray(box, np.float64)
        uv, z = project(np.asarray(X, np.float64)[None], K, T)
        errs.append(math.inf if z[0] <= cfg.near_m else float(np.linalg.norm(uv[0] - centre(b)) / box_size(b)))
    return float(np.median(errs)) if errs else 0.0


def elsewhere(t: Track, lm: Landmark, keyframes: Dict[int, tuple], cfg: MapConfig) -> bool:
    """A triangulated track of a survey landmark's "same" views is another object than the landmark's own:
    the track's point projects off the landmark's survey boxes (median over its keyframes) *and* the
    landmark's position projects off the track's boxes (median over its views), both by more than
    ``track_gate`` box sizes. Either alone is no test: a big object's drive views triangulate metres off
    along their rays (its own car 9.6 m off: 3.6 box sizes from its survey boxes, 0.23 of its drive
    boxes), and every "same" view was associated within ``assoc_gate`` of the landmark's projection."""
    survey = [(o.box, keyframes[o.stamp_ns][1], keyframes[o.stamp_ns][2]) for o in lm.observations
              if o.source == "map" and o.stamp_ns in keyframes]
    if not survey or t.X is None or lm.X is None:
        return False
    drive = [(d.box, v.K, v.T) for v, d in zip(t.views, t.dets)]
    return (_median_reprojection(t.X, survey, cfg) > cfg.track_gate
            and _median_reprojection(lm.X, drive, cfg) > cfg.track_gate)


def settle_same(obs: Any, keyframes: Dict[int, tuple], cfg: MapConfig, summ: DriveSummary) -> List[Track]:
    """Per positioned survey landmark, its "same" views of this drive (``Observer.same_views``) as one track,
    refined as the candidate tracker refines its tracks: when the track triangulates with at least
    ``appeared_min_views`` views, holds at least half of the landmark's same views, could be another object
    (not ``overlaps``: a sign whose landmark is placed 0.8 m off, sigma 0.7 m, was ``elsewhere`` by its
    boxes) and is ``elsewhere`` (not the landmark's object), the views leave the landmark (*missed* where it was certain to be missed
    without them, ``Observer.withdraw_same_view``) and the track is a candidate new object. The synthetic
    street moves objects (a car 5.6 m on, a sign 2.3 m): the removed object's landmark took the moved one's
    detections as "same", so neither the removal nor the new object was found. Returns the candidates."""
    out: List[Track] = []
    refine = Tracker(replace(cfg, box_position=0))._refine  # the decision needs no fitted box (and rejects most)
    for lid, rows in getattr(obs, "same_views", {}).items():
        lm = obs.landmarks.get(lid)
        if lm is None or lm.X is None or len(rows) < cfg.appeared_min_views:
            continue
        rows = sorted(rows, key=lambda r: r[1].index)
        t = Track([r[1] for r in rows], [r[2] for r in rows])
        refine(t)  # the views it gates out stay the landmark's
        if (not t.ok or len(t.views) < max(cfg.appeared_min_views, 0.5 * len(rows)) or overlaps(t, lm)
                or not elsewhere(t, lm, keyframes, cfg)):
            continue
        if cfg.box_position:
            Tracker(cfg)._refine(t)  # its reported position: the fitted box (the gates passed: no view leaves)
        kept = {id(v) for v in t.views}
        for o, v, _d, missed, lo in rows:
            if id(v) in kept:
                obs.withdraw_same_view(lid, o, missed, lo)
        summ.candidates["a survey landmark's same views of another object: given back"] += len(t.views)
        out.append(t)
    return out


def _candidates(obs: Observer, store: MapStore, cfg: MapConfig, summ: DriveSummary) -> List[Landmark]:
    keyframes = store.keyframes()
    boxes = survey_boxes(store)
    seen = getattr(obs, "drive_stamps", None)  # every frame of the drive with a detection of the landmark
    if seen is None:  # an observer without it: this batch's observations and the moved views
        seen = {lid: {o.stamp_ns for o in v if o.source == "drive"} for lid, v in obs.observations.items()}
        for lid, stamps in getattr(obs, "moved_stamps", {}).items():  # still a detection beside a candidate
            seen[lid] = seen.get(lid, set()) | stamps
    out = []
    tracks = obs.tracker.finish()
    kf = {stamp: (size, K, T) for stamp, _f, size, K, T in keyframes}
    ray_tracker = getattr(obs, "ray_tracker", None)
    if ray_tracker is not None:
        tracks += settle_rays(obs, ray_tracker.finish(), kf, cfg, summ)
    # the landmark keeps its drive stamps in ``seen``: it is "seen beside" its given-back track, so only the
    # distance rule (overlaps) could explain the track by it, which ``elsewhere`` already ruled out
    tracks += settle_same(obs, kf, cfg, summ)
    for t in tracks:
        if not t.ok or len(t.views) < cfg.appeared_min_views:
            summ.candidates["not triangulated (1 view or inconsistent)"] += len(t.views)
            continue
        lm = _new_landmark(t, store, keyframes, cfg, summ, seen, boxes)
        if lm is not None:
            out.append(lm)
    born, merged = merge_split([lm for lm in out if not lm.id], cfg)
    summ.candidates["new, merged into another track of the same object"] += merged
    return [lm for lm in out if lm.id] + born


def split_radius(a: Landmark, b: Landmark, cfg: MapConfig) -> float:
    """How far apart two new objects of one drive (never in the same frame) may be and still be one object
    seen in turns: twice the larger explain radius, plus twice their combined 1-sigma position uncertainty
    (a track of a few views far from the camera triangulates a metre or more off: a bollard's second track
    3.4 m from its first, sigma 1.2 m, was a second APPEARED on one object)."""
    sig = math.hypot(a.sigma_m, b.sigma_m)
    return 2 * max(explain_radius(a.size_m, cfg), explain_radius(b.size_m, cfg)) + (2 * sig if math.isfinite(sig)
                                                                                    else 0.0)


def merge_split(new: List[Landmark], cfg: MapConfig) -> Tuple[List[Landmark], int]:
    """New objects of one drive that are one object seen in turns: the same category, never in the same
    frame, and within ``split_radius`` of each other (a big object whose visible part, and so its box
    centre, shifts as the camera passes splits into tracks that triangulate metres apart).
    Returns the merged list (the one with more views keeps its position) and how many were merged."""
    out: List[Landmark] = []
    merged = 0
    for lm in sorted(new, key=lambda x: -len(x.observations)):
        stamps = {o.stamp_ns for o in lm.observations}
        for big in out:
            if (big.category == lm.category and float(np.linalg.norm(big.X - lm.X)) <= split_radius(big, lm, cfg)
                    and not stamps & {o.stamp_ns for o in big.observations}):
                big.observations += lm.observations
                big.counts = big.counts.add(lm.counts)
                big.views += lm.views
                merged += 1
                break
        else:
            out.append(lm)
    return out, merged


def write_drive(store: MapStore, drive: str, fp: str, obs: Observer, new: List[Landmark], cfg: MapConfig,
           summ: DriveSummary, stamps: List[int]) -> None:
    stats = {"frames_read": summ.frames_read, "processed": summ.processed, "skipped": dict(summ.skipped),
             "far_frames": summ.far_frames, "candidates": dict(summ.candidates)}
    with store.transaction() as con:
        if store.drive_id(fp) is not None:  # a concurrent update of the same drive landed first
            summ.outcome = "already in the map (written by a concurrent update)"
            return
        did = store.add_drive(con, "drive", str(Path(drive).resolve()), fp, stamps, summ.frames_read,
                              summ.processed, stats)
        fold_new_landmarks(store, con, did, obs, new, cfg)
        apply_evidence(store, con, did, obs, cfg, summ)
        summ.outcome = "written"


def fold_new_landmarks(store: MapStore, con: Any, did: int, obs: Any, new: List[Landmark], cfg: MapConfig) -> None:
    """Inside drive ``did``'s transaction: candidate new objects into ``obs``' evidence (``evidence``,
    ``observations``, ``stamps`` dicts by landmark id; an ``Observer`` or a live batch), inserting the
    drive-born landmarks (the same new object twice, this drive or a concurrent one meanwhile: one)."""
    for lm in new:
        if lm.id:  # evidence for an existing landmark (a replaced object)
            obs.evidence[lm.id] = obs.evidence.get(lm.id, Counts()).add(lm.counts)
            obs.observations.setdefault(lm.id, []).extend(lm.observations)
            s = [o.stamp_ns for o in lm.observations] + list(obs.stamps.get(lm.id, ()))
            obs.stamps[lm.id] = (min(s), max(s))
            continue
        rad = explain_radius(lm.size_m, cfg)
        r = np.full(3, rad)
        twin = [o for o in store.landmarks(store.ids_in_box(lm.X - r, lm.X + r))  # survey ones: _new_landmark
                if o.X is not None and o.origin == "drive" and o.category == lm.category
                and np.linalg.norm(o.X - lm.X) <= rad]
        if twin:
            lid = twin[0].id
        else:
            lid = store.insert_landmark(con, lm, did)
            store.add_event(con, lid, did, None, lm.status, lm.confidence, (None, None))
        c = obs.evidence.setdefault(lid, Counts())
        obs.evidence[lid] = c.add(lm.counts)
        obs.observations.setdefault(lid, []).extend(lm.observations)
        s = [o.stamp_ns for o in lm.observations]
        obs.stamps[lid] = (min(s), max(s))


def apply_evidence(store: MapStore, con: Any, did: int, obs: Any, cfg: MapConfig, summ: DriveSummary) -> None:
    """Inside drive ``did``'s transaction: ``obs``' evidence and observations per landmark added to the
    drive's evidence rows (a row the drive already has, e.g. an earlier batch of a live drive, is summed
    with), each touched landmark re-decided from its evidence per drive (``evidence.vote``), an event per
    status change. ``obs.withdrawn`` (a live drive): observations an earlier batch wrote that are no longer
    the landmark's (``Observer._check_place``) are deleted."""
    for lid, o in getattr(obs, "withdrawn", []):
        con.execute("DELETE FROM observations WHERE id = (SELECT id FROM observations WHERE landmark_id = ? AND"
                    " drive_id = ? AND source = 'drive' AND stamp_ns = ? AND kind = ? AND x1 = ? AND y1 = ? AND"
                    " x2 = ? AND y2 = ? LIMIT 1)", (lid, did, int(o.stamp_ns), o.kind, *(float(v) for v in o.box)))
    for lid, c in obs.evidence.items():
        a, b = obs.stamps.get(lid, (None, None))
        old = con.execute("SELECT same, changed, missed, appeared, scored, logodds, first_stamp_ns, last_stamp_ns"
                          " FROM evidence WHERE landmark_id = ? AND drive_id = ?", (lid, did)).fetchone()
        if old is None:
            con.execute("INSERT INTO evidence(landmark_id, drive_id, same, changed, missed, appeared, scored, logodds,"
                        " first_stamp_ns, last_stamp_ns) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (lid, did, c.same, c.changed, c.missed, c.appeared, c.scored, float(c.logodds), a, b))
        else:
            s = Counts(*(int(v) for v in old[:5]), float(old[5])).add(c)
            a = min((x for x in (a, old[6]) if x is not None), default=None)
            b = max((x for x in (b, old[7]) if x is not None), default=None)
            con.execute("UPDATE evidence SET same = ?, changed = ?, missed = ?, appeared = ?, scored = ?, logodds = ?,"
                        " first_stamp_ns = ?, last_stamp_ns = ? WHERE landmark_id = ? AND drive_id = ?",
                        (s.same, s.changed, s.missed, s.appeared, s.scored, float(s.logodds), a, b, lid, did))
        store.add_observations(con, lid, did, obs.observations.get(lid, []))
        lm = store.landmarks([lid])[0]  # with its evidence rows per drive, this drive's included
        v = vote(lm, lm.drive_counts, cfg)
        status, conf = v.status, v.confidence
        store.set_decision(con, lid, did, v)
        if status != lm.status:
            store.add_event(con, lid, did, lm.status, status, conf, (a, b), v.reason)
            summ.events[f"{lm.status} -> {status}"] += 1
        summ.evidence = summ.evidence.add(c)
    summ.landmarks_touched = len(obs.evidence)


def read_drive(pipe: Any, drive: str, values: Dict[str, Any], detections_topic: str, summ: DriveSummary,
               progress: bool = False) -> Iterator[Tuple[int, Any, Any, Any]]:
    """(stamp_ns, frame, pipeline result, live EncodedView) of every processed frame of a drive, in bag
    order; frames read, processed and skipped (by reason) are counted in ``summ``. Only the model: the
    store is not read (``objcd fleet`` runs this on its workers)."""
    count, frames = seams.drive_frames(drive, values, detections_topic, summ.problems)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max(0, count), unit="frame", file=sys.stderr, desc="map update", leave=False)
    try:
        for ns, fr in frames:
            summ.frames_read += 1
            if bar is not None:
                bar.update(1)
            if isinstance(fr, tuple):
                summ.skipped[fr[0].value] += 1
                continue
            if fr.pose is None or fr.K is None:
                summ.skipped["no pose or camera_info"] += 1
                continue
            res = pipe.process(fr)
            if not res.ok:
                summ.skipped[res.reason.value] += 1
                continue
            summ.processed += 1
            yield ns, fr, res, res.live_view
    finally:
        if bar is not None:
            bar.close()


def observe_frame(obs: Observer, live: LiveFrame, summ: DriveSummary) -> None:
    """One processed frame into the drive's evidence (and its counts into ``summ``)."""
    st = obs.step(live)
    summ.far_frames += int(st.far)
    summ.visible += st.visible
    summ.associated += st.associated
    summ.missed += st.missed
    summ.unassociated += st.unassociated
    summ.map_ms.append(st.ms)


def finish_drive(store: MapStore, drive: str, fp: str, obs: Observer, cfg: MapConfig, summ: DriveSummary,
                 stamps: List[int]) -> DriveSummary:
    """Candidates triangulated, then the drive written in one transaction (or the store left unchanged
    when the drive observed nothing)."""
    new = _candidates(obs, store, cfg, summ)
    if obs.moved_views:
        summ.candidates["changed views of another object: missed"] += obs.moved_views
    if not obs.evidence and not new:
        summ.outcome = ("far from every landmark: nothing observed, the store is unchanged" if summ.processed
                        else "no frame could be used: the store is unchanged")
        return summ
    write_drive(store, drive, fp, obs, new, cfg, summ, stamps)
    return summ


def update_drive(store: MapStore, pipe: Any, drive: str, values: Dict[str, Any], cfg: MapConfig,
                 detections_topic: str, progress: bool = False) -> DriveSummary:
    """Read one drive through the pipeline and the observer, then write it (one transaction)."""
    summ = DriveSummary(bag=drive)
    if not Path(drive).exists():
        raise FileNotFoundError(f"{drive}: no such bag")
    fp = seams.bag_fingerprint(drive)
    if store.drive_id(fp) is not None:
        summ.outcome = "already in the map (same fingerprint): nothing changed"
        return summ
    obs = Observer(cfg, LandmarkCache(store), cfg.live_max_gap)
    stamps: List[int] = []
    for ns, fr, res, lv in read_drive(pipe, drive, values, detections_topic, summ, progress):
        stamps.append(ns)
        observe_frame(obs, live_frame(fr, res, lv, pipe), summ)
    return finish_drive(store, drive, fp, obs, cfg, summ, stamps)


def survey_values(values: Dict[str, Any], store: MapStore) -> Dict[str, Any]:
    """The parameters with a keyframe capacity that holds every survey keyframe of the store."""
    return {**values, "keyframe_capacity": max(int(values["keyframe_capacity"]), len(store.keyframes()))}


def update_map(db: str, drives: List[str], values: Dict[str, Any], cfg: MapConfig, detections_topic: str = "",
               map_bag: Optional[str] = None, model: Any = None, progress: bool = False,
               log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> List[DriveSummary]:
    """Fold drives into the store at ``db`` (each its own transaction)."""
    from .build import load_survey_keyframes

    store = open_store(db)
    try:
        survey = store.survey()
        if survey is None:
            raise ValueError(f"{db}: the map store has no survey (build it with objcd map build)")
        bag = map_bag or survey[1]
        if not Path(bag).exists():
            raise FileNotFoundError(f"{db}: its survey bag {bag} is gone; give it with --map MAP_BAG")
        known: Dict[str, DriveSummary] = {}
        for d in drives:  # drives already in the store need neither the model nor the keyframes
            if not Path(d).exists():
                raise FileNotFoundError(f"{d}: no such bag")
            if store.drive_id(seams.bag_fingerprint(d)) is not None:
                known[d] = DriveSummary(bag=d, outcome="already in the map (same fingerprint): nothing changed")
        if len(known) == len(drives):
            return [known[d] for d in drives]
        t0 = time.perf_counter()
        values = survey_values(values, store)
        pipe = seams.open_pipeline(values, model, log)  # every survey keyframe held (EGMNet's nearest one)
        try:
            enc = from_store(store, pipe, log)
            n = load_survey_keyframes(pipe, bag, values, enc)
            log(f"{n} survey keyframes from {bag} ({enc.hits} from their stored encodings) in "
                f"{time.perf_counter() - t0:.1f} s")
            return [known.get(d) or update_drive(store, pipe, d, values, cfg, detections_topic, progress)
                    for d in drives]
        finally:
            pipe.close()
    finally:
        store.close()
