"""Landmarks, their evidence counts and the one decision per landmark.

Evidence of a live frame for a visible landmark: *same* (a detection associated to it,
same category, the change net does not call it changed), *changed* (associated, but
another category or change distance above the model's ``change_threshold``),
*missed* (visible and large enough, no detection associated). Landmarks the camera
could not see get no evidence. A new object found by a drive (``origin`` 'drive')
carries *appeared*: the live views that triangulated it. Beside the counts, per drive:
*scored* (associated views of the landmark's category the change net scored) and
*logodds* (the sum of their change log-odds, each clipped to +-``logodds_clip``).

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

The change scores (``score_change``, for a positioned survey landmark the counts leave UNCHANGED, or
whose CHANGED the per-drive vote below overturns): a drive with at least ``logodds_views`` scored
views votes CHANGE when the mean of their clipped log-odds is at least ``logodds_drive``, else
UNCHANGED (``score_vote``); the landmark is CHANGED when at least ``logodds_drives`` drives vote and
none says UNCHANGED. Each view alone may be below the per-view threshold: a replaced object scores
0.6-0.9 in most of its views where an unchanged one scores 0.2-0.5; a few high views among many low
ones give a low mean. Two drives, because one drive's errors are systematic (its light, its
look-alike): an unchanged pedestrian one drive sees at a mean of 1.2 the next sees at 0.5.

Then the per-drive vote (``vote``, over the evidence rows of each drive): a drive with at least
``vote_min_views`` expected views of the landmark votes UNCHANGED when more than ``vote_same_share``
of them were *same*, else CHANGE; a CHANGED or DISAPPEARED of the sums stands only when no voting
drive says UNCHANGED (a drive that saw it less does not veto), else UNCHANGED. A second drive is no second chance for a
systematic error of one drive's views.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .config import MapConfig

STATUSES = ("UNCHANGED", "CHANGED", "APPEARED", "DISAPPEARED", "UNOBSERVED")
VOTED = ("CHANGED", "DISAPPEARED")  # the changes of a survey landmark that need every voting drive
KINDS = ("same", "changed", "missed", "appeared")


@dataclass
class Counts:
    same: int = 0
    changed: int = 0
    missed: int = 0
    appeared: int = 0
    scored: int = 0  # associated views of the landmark's category with a change score
    logodds: float = 0.0  # the sum of their clipped change log-odds (``view_logodds``)

    def add(self, other: "Counts") -> "Counts":
        return Counts(self.same + other.same, self.changed + other.changed, self.missed + other.missed,
                      self.appeared + other.appeared, self.scored + other.scored, self.logodds + other.logodds)

    def minus(self, other: "Counts") -> "Counts":
        return Counts(self.same - other.same, self.changed - other.changed, self.missed - other.missed,
                      self.appeared - other.appeared, self.scored - other.scored, self.logodds - other.logodds)

    @property
    def mean_logodds(self) -> float:
        """The mean change log-odds of the scored views (0 without any)."""
        return self.logodds / self.scored if self.scored else 0.0

    def as_dict(self) -> Dict[str, int]:
        return {k: int(getattr(self, k)) for k in KINDS}

    def __bool__(self) -> bool:
        return any(getattr(self, k) for k in KINDS)

    @property
    def expected(self) -> int:
        """Views in which the landmark was visible (same + changed + missed)."""
        return self.same + self.changed + self.missed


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
    """A physical object of the map; ``id`` 0 until stored. ``X`` None while tentative. Two points: ``X``
    is the point of its box-centre rays (association, projection, visibility: what live box centres are
    compared with); ``centre`` the centre of its fitted 3D box when there is one (``geometry.fit_box``),
    the reported ``position``."""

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
    drive_counts: List[Tuple[int, Counts]] = field(default_factory=list)  # the store's evidence rows per drive
    centre: Optional[np.ndarray] = None  # the fitted 3D box's centre (None: none fitted, the position is X)

    @property
    def tentative(self) -> bool:
        return self.X is None

    @property
    def position(self) -> Optional[np.ndarray]:
        """The reported position (store, export, evaluation, show): the fitted 3D centre, else ``X``;
        None while tentative."""
        if self.X is None:
            return None
        return self.X if self.centre is None else self.centre


def view_logodds(p: float, clip: float) -> float:
    """A view's change log-odds from the change net's probability ``p``, clipped to [-clip, clip] (one
    confident view must not outvote many: the net is calibrated per pair, not per object)."""
    q = min(max(float(p), 1e-9), 1.0 - 1e-9)
    return float(np.clip(math.log(q / (1.0 - q)), -clip, clip))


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


@dataclass
class Verdict:
    """A landmark's decision with its per-drive votes: ``votes`` is (drive id, the status that drive's
    own counts give, or "" when it saw the landmark in fewer than ``vote_min_views`` views);
    ``score_votes`` (drive id, ``score_vote`` of that drive)."""

    status: str
    confidence: float
    total: Counts
    votes: List[Tuple[int, str]]
    reason: str
    score_votes: List[Tuple[int, str]] = field(default_factory=list)


def total_of(per_drive: Sequence[Tuple[int, Counts]]) -> Counts:
    out = Counts()
    for _d, c in per_drive:
        out = out.add(c)
    return out


def drive_vote(c: Counts, cfg: MapConfig) -> str:
    """One drive's vote on a landmark from its own counts: "UNCHANGED" when it saw the surveyed object as it
    was in more than ``vote_same_share`` of its expected views, "CHANGE" otherwise (its changed and missed
    views together: a removed car one drive misses and sees a neighbour's box for is a change in both), ""
    when it saw the landmark in fewer than ``vote_min_views`` expected views (or the vote is off)."""
    if not cfg.vote_min_views or c.expected < cfg.vote_min_views:
        return ""
    return "UNCHANGED" if c.same > cfg.vote_same_share * c.expected else "CHANGE"


def score_vote(c: Counts, cfg: MapConfig) -> str:
    """One drive's vote from its change scores: "CHANGE" when the mean log-odds of its scored views is at
    least ``logodds_drive``, "UNCHANGED" below, "" with fewer than ``logodds_views`` scored views (or the
    rule off: ``logodds_drives`` 0)."""
    if not cfg.logodds_drives or c.scored < max(1, cfg.logodds_views):
        return ""
    return "CHANGE" if c.mean_logodds >= cfg.logodds_drive else "UNCHANGED"


def score_change(lm: Landmark, per_drive: Sequence[Tuple[int, Counts]], cfg: MapConfig
                 ) -> Tuple[bool, List[Tuple[int, str]], str, float]:
    """(CHANGED by the change scores, the per-drive ``score_vote``s, why, the voting drives' mean log-odds):
    a positioned survey landmark with at least ``logodds_drives`` voting drives and none voting UNCHANGED."""
    votes = [(int(d), score_vote(c, cfg)) for d, c in per_drive]
    voting = [(d, c) for (d, c), (_d, s) in zip(per_drive, votes) if s]
    if lm.origin != "map" or lm.tentative or not cfg.logodds_drives or len(voting) < cfg.logodds_drives:
        return False, votes, "", 0.0
    if any(s == "UNCHANGED" for _d, s in votes):
        return False, votes, "", 0.0
    n = sum(c.scored for _d, c in voting)
    mean = sum(c.logodds for _d, c in voting) / n
    each = ", ".join(f"drive {d} {c.mean_logodds:.2f} of {c.scored}" for d, c in voting)
    return True, votes, f"mean change log-odds {mean:.2f} over {n} scored views ({each})", mean


def _score_verdict(total: Counts, votes: List[Tuple[int, str]], svotes: List[Tuple[int, str]], why: str,
                   mean: float, cfg: MapConfig, before: str) -> Verdict:
    sat = min(1.0, total.expected / max(1, cfg.full_confidence_views))
    conf = round(1.0 / (1.0 + math.exp(-mean)) * sat, 4)
    return Verdict("CHANGED", conf, total, votes, f"CHANGED on the change scores ({before}): {why}", svotes)


def vote(lm: Landmark, per_drive: Sequence[Tuple[int, Counts]], cfg: MapConfig) -> Verdict:
    """The decision of ``decide`` over the sums of ``per_drive`` ((drive id, counts) per drive), then the
    per-drive vote: a CHANGED / DISAPPEARED stands only when every drive with at least
    ``vote_min_views`` expected views saw it unchanged (``drive_vote``); else UNCHANGED. A positioned
    survey landmark left UNCHANGED (by the counts, or by the vote on a CHANGED) is CHANGED when its
    change scores say so (``score_change``)."""
    total = total_of(per_drive)
    status, conf = decide(lm, total, cfg)
    votes = [(int(d), drive_vote(c, cfg)) for d, c in per_drive]
    by_score, svotes, swhy, smean = score_change(lm, per_drive, cfg)
    if status not in VOTED or not cfg.vote_min_views:
        if status == "UNCHANGED" and by_score:
            return _score_verdict(total, votes, svotes, swhy, smean, cfg, "the counts say UNCHANGED")
        return Verdict(status, conf, total, votes, f"{status} on the sums", svotes)
    voting = [d for d, s in votes if s]
    against = [d for d, s in votes if s == "UNCHANGED"]
    n = max(1, total.expected)
    sat = min(1.0, n / max(1, cfg.full_confidence_views))
    if not against:
        return Verdict(status, conf, total, votes, f"{status}: the sums, and no drive that saw it in >= "
                       f"{cfg.vote_min_views} views ({len(voting)}) saw it unchanged", svotes)
    counts = dict(per_drive)
    why = ", ".join(f"drive {d} saw it unchanged in {counts[d].same} of {counts[d].expected} views" for d in against)
    if status == "CHANGED" and by_score:
        return _score_verdict(total, votes, svotes, swhy, smean, cfg, f"the counts' vote: {why}")
    return Verdict("UNCHANGED", round(total.same / n * sat, 4), total, votes,
                   f"UNCHANGED: the sums say {status}, but {why}", svotes)
