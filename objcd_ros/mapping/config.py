"""The object map's thresholds (one dataclass; docs/map.md explains each).

``objcd map build|update --set NAME=VALUE`` sets these by name (``map_`` prefix
optional) beside the change node's own parameters.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Dict, Tuple


@dataclass
class MapConfig:
    # ---- tracking detections over views into landmarks (survey and live candidates)
    track_gate: float = 0.6  # reprojection error gate, box sizes (|uv - centre| / sqrt(w h))
    size_ratio_gate: float = 2.2  # metric sizes of two views of one object agree within this factor
    appearance_weight: float = 0.5  # cost of (1 - cosine similarity) of the RoI embeddings
    category_mismatch_cost: float = 1.0  # live association only (a replaced object changes category)
    mismatch_aspect_gate: float = 4.0  # ... and then its box's height / width within this factor of the landmark's
    max_gap_views: int = 4  # a track takes a new view at most this many views after its last one
    min_views: int = 2  # views for a triangulated landmark
    min_parallax_deg: float = 1.5  # largest angle between the rays of a landmark's views
    near_m: float = 1.0  # depth range of a landmark in a view, m
    far_m: float = 120.0
    max_sigma_m: float = 2.0  # a triangulated point less certain than this (1 sigma, m) stays tentative
    box_position: int = 1  # reported position: 1 its fitted 3D box's centre, 0 its box-centre rays' point (which
    # association, projection and visibility use either way)
    cut_box_size: int = 0  # 1: a border-cut box bounds the size ratio from above (0: it is left out of it)
    survey_absorb: int = 0  # 1: the survey's fragments rejoin the triangulated track they fit (Tracker.absorb)
    min_survey_support: float = 0.4  # survey keyframes with the landmark / keyframes that should see it
    ray_min_views_missed: int = 2  # a tentative landmark (rays.py) can be missed once the survey saw it this often
    # ---- visibility
    min_box_px: float = 10.0  # projected sqrt(w h) below this: too small to be detected
    min_inside: float = 0.6  # share of the projected box inside the image
    occlusion_cover: float = 0.6  # share of the projected box covered by nearer landmarks' boxes
    # ---- live association
    assoc_gate: float = 1.0  # reprojection gate, box sizes
    egmnet_weight: float = 0.5  # cost of (1 - EGMNet match probability) against the nearest keyframe
    use_change_net: int = 1  # 1: the change net's distance can make an associated landmark "changed"
    change_score_min: float = 0.7  # and only above this score too (the shipped model's score is a probability;
    # its per-pair threshold 0.5 calls many views of unchanged objects changed); 0: the model's threshold alone
    live_max_gap: int = 10  # live frames a candidate new object may go unseen
    # ---- decision (counts over all drives)
    min_visible: int = 3  # expected observations (seen + missed) before any decision
    disappeared_share: float = 0.8  # missed / expected at least this (and >= min_missed): DISAPPEARED
    min_missed: int = 3
    changed_share: float = 0.7  # changed / seen at least this (and >= min_changed): CHANGED
    min_changed: int = 3
    vote_min_views: int = 4  # a drive with this many expected views of a landmark votes on a change (evidence.vote):
    vote_same_share: float = 0.3  # UNCHANGED when more than this share of them were same (a CHANGED / DISAPPEARED of
    # the sums then becomes UNCHANGED), else CHANGE; vote_min_views 0: the sums alone
    # the change scores (evidence.score_change): a positioned survey landmark the counts leave UNCHANGED is
    # CHANGED when >= logodds_drives drives have >= logodds_views scored views each and every such drive's mean
    # change log-odds is >= logodds_drive; logodds_drives 0: off
    logodds_clip: float = 3.0  # a view's log-odds clipped to +-this (p 0.047 .. 0.953)
    logodds_drive: float = 0.45  # (p 0.61 as the geometric mean of the odds; 0.75 for a model without the change
    # combiner: set on streets 21-22 for each calibration, docs/map.md)
    logodds_views: int = 6
    logodds_drives: int = 2
    appeared_min_views: int = 5  # live views of a new object, triangulated consistently (the issue: >= 2)
    appeared_survey_views: int = 2  # survey keyframes that should have seen it (else UNOBSERVED)
    explain_radius_m: float = 1.5  # an earlier drive's new object this close (x2) explains a new one; replace radius
    full_confidence_views: int = 10  # confidence saturates at this many expected observations


def _ranges() -> Dict[str, Tuple[float, float]]:
    return {f.name: (0.0, 1e6) for f in fields(MapConfig)}


def map_field(name: str) -> str:
    """The MapConfig field a --set NAME means, or "" when none."""
    names = {f.name for f in fields(MapConfig)}
    if name in names:
        return name
    if name.startswith("map_") and name[4:] in names:
        return name[4:]
    return ""


def set_value(cfg: MapConfig, name: str, value: Any) -> None:
    """Set one threshold with a type and range check (ValueError with one line otherwise)."""
    field = next(f for f in fields(MapConfig) if f.name == name)
    typ = type(getattr(MapConfig(), name))
    try:
        v = typ(value)
        if typ is int and float(value) != int(v):
            raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"--set {name}: expected {typ.__name__}, got {value!r}") from None
    lo, hi = _ranges()[field.name]
    if not lo <= v <= hi:
        raise ValueError(f"--set {name}: {v} outside [{lo:g}, {hi:g}]")
    setattr(cfg, name, v)
