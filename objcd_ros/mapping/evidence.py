"""Landmarks, their evidence counts and the one decision per landmark.

Evidence of a live frame for a visible landmark: *same* (a detection associated to it,
same category, the change net does not call it changed), *changed* (associated, but
another category or change distance above the model's ``change_threshold``),
*missed* (visible and large enough, no detection associated). Landmarks the camera
could not see get no evidence. A new object found by a drive (``origin`` 'drive')
carries *appeared*: the live views that triangulated it.

Decision over the sums of all drives (n = same + changed + missed, the expected views):
- n < ``min_visible``: UNOBSERVED (not enough visible evidence);
- missed >= ``min_missed`` and missed / n >= ``disappeared_share``: DISAPPEARED (a drive-born
  object that is then mostly missed was transient: UNCHANGED against the survey);
- changed >= ``min_changed`` and changed / (same + changed) >= ``changed_share``: CHANGED;
- a tentative landmark (no position: its evidence comes from its survey ray, rays.py) otherwise
  UNCHANGED;
- else UNCHANGED. A drive-born object whose place the survey should have seen
  (``survey_views >= appeared_survey_views``) is APPEARED, otherwise UNOBSERVED.
Confidence: the share of the expected views that support the status, times
min(1, n / ``full_confidence_views``); 0 for UNOBSERVED.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from .config import MapConfig

STATUSES = ("UNCHANGED", "CHANGED", "APPEARED", "DISAPPEARED", "UNOBSERVED")
KINDS = ("same", "changed", "missed", "appeared")


@dataclass
class Counts:
    same: int = 0
    changed: int = 0
    missed: int = 0
    appeared: int = 0

    def add(self, other: "Counts") -> "Counts":
        return Counts(self.same + other.same, self.changed + other.changed, self.missed + other.missed,
                      self.appeared + other.appeared)

    def as_dict(self) -> Dict[str, int]:
        return {k: int(getattr(self, k)) for k in KINDS}

    def __bool__(self) -> bool:
        return any(getattr(self, k) for k in KINDS)


@dataclass
class Observation:
    """A detection associated with a landmark (``source`` 'map' for survey keyframes, 'drive')."""

    source: str
    stamp_ns: int
    box: Tuple[float, float, float, float]
    category: str
    score: float = 1.0
    kind: str = "survey"  # survey | same | changed | appeared
    match_p: Optional[float] = None  # EGMNet match probability against the nearest keyframe
    change_distance: Optional[float] = None


@dataclass
class Landmark:
    """A physical object of the map; ``id`` 0 until stored. ``X`` None while tentative."""

    category: str
    X: Optional[np.ndarray]
    size_m: np.ndarray
    sigma_m: float = float("inf")
    emb: Optional[np.ndarray] = None
    origin: str = "map"
    id: int = 0
    views: int = 0
    survey_views: int = 0
    status: str = "UNOBSERVED"
    confidence: float = 0.0
    counts: Counts = field(default_factory=Counts)
    observations: List[Observation] = field(default_factory=list)  # survey ones loaded for association

    @property
    def tentative(self) -> bool:
        return self.X is None


def decide(lm: Landmark, total: Counts, cfg: MapConfig) -> Tuple[str, float]:
    """(status, confidence) of a landmark from its evidence summed over all drives."""
    n = total.same + total.changed + total.missed
    sat = min(1.0, n / max(1, cfg.full_confidence_views))
    drive_born = lm.origin == "drive"
    if n < cfg.min_visible and (lm.tentative or not drive_born):
        return "UNOBSERVED", 0.0
    if n >= cfg.min_visible and total.missed >= cfg.min_missed and total.missed / n >= cfg.disappeared_share:
        return ("UNCHANGED" if drive_born else "DISAPPEARED"), round(total.missed / n * sat, 4)
    if lm.tentative:  # a survey ray (rays.py) seen often enough: it is there
        return "UNCHANGED", round(total.same / n * sat, 4)
    if drive_born:
        if lm.survey_views < cfg.appeared_survey_views:
            return "UNOBSERVED", 0.0
        seen = total.appeared + total.same + total.changed
        share = seen / max(1, seen + total.missed)
        return "APPEARED", round(share * min(1.0, seen / max(1, cfg.full_confidence_views)), 4)
    seen = total.same + total.changed
    if total.changed >= cfg.min_changed and total.changed / max(1, seen) >= cfg.changed_share:
        return "CHANGED", round(total.changed / max(1, seen) * sat, 4)
    return "UNCHANGED", round(total.same / n * sat, 4)
