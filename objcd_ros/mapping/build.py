"""``objcd map build``: landmarks from the posed keyframes of a survey (map) bag.

Every keyframe is detected (the shipped model, or external boxes) and encoded by the
``ChangePipeline``; the ``Tracker`` associates detections across keyframes into
physical objects (multi-view triangulation, reprojection gating, category, RoI
appearance), and the survey is written to a new store in one transaction: the survey
drive, its keyframes (pose, K, size), every landmark (triangulated, or tentative with
no position) with its keyframe observations, and a creation event per landmark.
"""
from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from . import seams
from .config import MapConfig
from .encodings import SurveyEncodings, made_at_build
from .evidence import Landmark, Observation
from .store import display, open_store, store_exists
from .tracks import Detection, Track, Tracker, View


class MapInputError(ValueError):
    """A map bag the map cannot be built from (exit 2)."""


@dataclass
class BuildSummary:
    keyframes: int = 0
    keyframes_skipped: Counter = field(default_factory=Counter)
    detections: int = 0
    landmarks: int = 0
    tentative: int = 0
    tentative_views: Counter = field(default_factory=Counter)
    demoted: int = 0  # triangulated, but the survey's own keyframes contradict them
    categories: Counter = field(default_factory=Counter)
    seconds: float = 0.0

    def format(self, db: str) -> str:
        sk = f", skipped {dict(self.keyframes_skipped)}" if self.keyframes_skipped else ""
        cats = ", ".join(f"{k} {v}" for k, v in self.categories.most_common())
        tv = ", ".join(f"{k} view(s) {v}" for k, v in sorted(self.tentative_views.items()))
        return (f"{db}: {self.landmarks} landmarks ({self.landmarks - self.tentative} triangulated, "
                f"{self.tentative} tentative: {tv or 'none'}; {self.demoted} of them contradicted by the survey) from {self.detections} detections in "
                f"{self.keyframes} keyframes{sk}; {cats}; {self.seconds:.1f} s")


def _detections(kf: Any, model: Any) -> List[Detection]:
    enc = kf.encoded
    boxes = enc.boxes.detach().cpu().numpy().astype(np.float64)
    scores = enc.scores.detach().cpu().numpy().astype(np.float64)
    names = kf.class_names or [model.cfg.classes[int(i)] for i in enc.labels.tolist()]
    emb = seams.embeddings(enc)
    return [Detection(boxes[i], names[i], float(scores[i]), emb[i], i) for i in range(len(boxes))]


def read_survey(pipe: Any, bag: str, values: Dict[str, Any], summ: Optional[BuildSummary] = None,
                encodings: Optional[SurveyEncodings] = None) -> List[Tuple[View, str, List[Detection]]]:
    """(view, frame_id, detections) per usable keyframe, each added to the pipeline's keyframe store
    (from its stored encoding where ``encodings`` has one, else by the model)."""
    summ = summ or BuildSummary()
    external = values["detection_source"] == "external"
    if external and not values["map_detections_topic"]:
        raise ValueError("detection_source is external: name the map bag's detections topic "
                         "(--detections-topic or --set map_detections_topic=TOPIC)")
    out = []
    for fr, err in seams.keyframe_frames(bag, values, external):
        if err is not None:
            summ.keyframes_skipped[err.reason.value] += 1
            continue
        if fr.pose is None or fr.K is None:
            summ.keyframes_skipped["no pose" if fr.pose is None else "no camera_info"] += 1
            continue
        kf = pipe.add_keyframe(fr) if encodings is None else encodings.add_keyframe(pipe, fr)
        if not kf.ok:
            summ.keyframes_skipped[kf.reason.value] += 1
            continue
        view = View(fr.stamp_ns, fr.K, fr.pose, fr.size, len(out))
        out.append((view, fr.frame_id, _detections(kf, pipe.model)))
    if not out:
        why = ", ".join(f"{k} {v}" for k, v in summ.keyframes_skipped.items()) or "no keyframe images"
        raise MapInputError(f"map bag {bag}: no keyframe with a pose ({values['map_pose_topic']}) and camera_info "
                            f"({values['map_camera_info_topic']}) ({why}); landmarks need both")
    summ.keyframes = len(out)
    return out


def load_survey_keyframes(pipe: Any, bag: str, values: Dict[str, Any],
                          encodings: Optional[SurveyEncodings] = None) -> int:
    """Keyframes of the survey bag into the pipeline (for EGMNet at update), from their stored
    encodings where ``encodings`` has them."""
    return len(read_survey(pipe, bag, values, encodings=encodings))


def landmarks_from_tracks(tracks: List[Track]) -> List[Landmark]:
    """Landmarks (tentative ones included) with their survey observations, in survey order."""
    out = []
    for t in sorted(tracks, key=lambda t: (t.views[0].stamp_ns, t.dets[0].det_index)):
        size = t.size_m if t.size_m is not None else np.zeros(2)
        lm = Landmark(t.category, t.X if t.ok else None, size, t.sigma_m if t.ok else float("inf"), t.embedding(),
                      views=len(t.views), centre=t.centre if t.ok else None)
        lm.observations = [Observation("map", v.stamp_ns, tuple(float(x) for x in d.box), d.category, d.score)
                           for v, d in zip(t.views, t.dets)]
        out.append(lm)
    return out


def write_survey(db: str, bag: str, fingerprint: str, views: List[Tuple[View, str]], lms: List[Landmark],
                 stats: Dict[str, Any], skipped: int = 0, encodings: Optional[SurveyEncodings] = None) -> None:
    """A new store at ``db`` with the survey (drive row, keyframes, landmarks, observations, creation
    events, the keyframes' encodings made by ``encodings``) in one transaction; on any error the
    half-made file is removed."""
    store = open_store(db, create=True)
    ok = False
    try:
        with store.transaction() as con:
            did = store.add_drive(con, "survey", str(Path(bag).resolve()), fingerprint, [v.stamp_ns for v, _ in views],
                                  len(views) + skipped, len(views), stats)
            for view, fid in views:
                store.add_keyframe(con, did, view.stamp_ns, fid, view.size, view.K, view.T)
            if encodings is not None:
                store.add_survey_encodings(con, did, encodings.key, encodings.made)
            for lm in lms:
                lid = store.insert_landmark(con, lm, did)
                store.add_observations(con, lid, did, lm.observations)
                s = [o.stamp_ns for o in lm.observations]
                store.add_event(con, lid, did, None, lm.status, 0.0, (min(s), max(s)))
        ok = True
    finally:
        if ok:
            store.close()
        else:  # a half-made store is no store: remove it
            store.discard()


def check_support(lms: List[Landmark], views: List[View], cfg: MapConfig) -> int:
    """Landmarks the survey itself contradicts become tentative: of the keyframes that should see a
    triangulated landmark (``visibility``, the other landmarks as occluders), fewer than
    ``min_survey_support`` have its detection (a wrong cross-view association puts a "scaled copy" of
    a row of objects where nothing is). Returns how many were demoted."""
    from .visibility import visibility

    pos = [lm for lm in lms if lm.X is not None]
    if not pos:
        return 0
    X = np.array([lm.X for lm in pos])
    S = np.array([lm.size_m for lm in pos])
    expected = np.zeros(len(pos), int)
    for v in views:
        expected += visibility(X, S, v.K, v.T, v.size, cfg).visible
    demoted = 0
    for lm, e in zip(pos, expected):
        if e > 0 and lm.views / e < cfg.min_survey_support:
            lm.X, lm.centre, lm.sigma_m = None, None, float("inf")
            demoted += 1
    return demoted


def survey_landmarks(survey: List[Tuple[View, str, List[Detection]]], cfg: MapConfig,
                     summ: Optional[BuildSummary] = None) -> List[Landmark]:
    """The survey's landmarks (tentative ones included) from its keyframes' detections: tracked,
    triangulated (with ``survey_absorb``, fragments rejoined: ``Tracker.absorb``) and checked against
    the survey itself (``check_support``)."""
    summ = summ if summ is not None else BuildSummary()
    tracker = Tracker(cfg)
    for k, (view, _fid, dets) in enumerate(survey):
        summ.detections += len(dets)
        tracker.add(view, dets, [(v, d) for v, _f, d in survey[max(0, k - 2):k] + survey[k + 1:k + 3]])
    tracker.finish()
    if cfg.survey_absorb:
        tracker.absorb()
    lms = landmarks_from_tracks(tracker.tracks)
    summ.demoted = check_support(lms, [v for v, _, _ in survey], cfg)
    return lms


def build_map(bag: str, db: str, values: Dict[str, Any], cfg: MapConfig, model: Any = None,
              log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> BuildSummary:
    """Build a new store at ``db`` from the survey bag."""
    t0 = time.perf_counter()
    if not Path(bag).exists():
        raise FileNotFoundError(f"map bag {bag} does not exist")
    if store_exists(db):
        raise ValueError(f"{display(db)} exists already; give a new map store path or database")
    summ = BuildSummary()
    pipe = seams.open_pipeline(values, model, log)
    try:
        made = made_at_build(pipe)
        survey = read_survey(pipe, bag, values, summ, made)
    finally:
        pipe.close()
    lms = survey_landmarks(survey, cfg, summ)
    write_survey(db, bag, seams.bag_fingerprint(bag), [(v, f) for v, f, _ in survey], lms,
                 {"detection_source": values["detection_source"],
                  "map_detections_topic": values["map_detections_topic"],
                  "keyframes_skipped": dict(summ.keyframes_skipped)}, sum(summ.keyframes_skipped.values()), made)
    summ.landmarks = len(lms)
    summ.tentative = sum(lm.tentative for lm in lms)
    summ.tentative_views.update(lm.views for lm in lms if lm.tentative)
    summ.categories.update(lm.category for lm in lms)
    summ.seconds = time.perf_counter() - t0
    return summ
