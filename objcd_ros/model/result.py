"""Typed results of ``OBJCDNet.infer`` (numpy only, ready to fill ROS messages)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from .status import ChangeStatus


@dataclass
class Detections:
    """Objects of one view: boxes (N, 4) float32 xyxy pixels, labels (N,) int64 indices
    into ``class_names``, scores (N,) float32 (1.0 for given boxes)."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    class_names: List[str]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def name(self, i: int) -> str:
        return self.class_names[int(self.labels[i])]


@dataclass(kw_only=True)
class ObjectChange:
    """One row of an ObjectChangeArray: a live object, or an unmatched keyframe object.

    Indices are -1 (and box/class/score None) for the side that has no object.
    ``confidence`` is the matching confidence that gamma was compared with (by
    default the match gate's probability, see ``match_confidence``; 0.0 when
    unmatched); ``distance`` the change distance d (NaN when unmatched); ``change_score``
    what the change threshold was compared with (d, or the change head's calibrated
    probability with ``change_score: probability``). Built with
    keywords only.
    """

    status: ChangeStatus
    live_index: int
    keyframe_index: int
    live_box: Optional[np.ndarray]
    keyframe_box: Optional[np.ndarray]
    live_class: Optional[str]
    keyframe_class: Optional[str]
    live_score: Optional[float]
    keyframe_score: Optional[float]
    confidence: float
    distance: float
    change_score: float = float("nan")  # what change_threshold was compared with: d, or the change probability


@dataclass
class ChangeResult:
    """Everything ``infer`` found for one (live, keyframe) pair.

    ``S``: (n_keyframe, m_live) matching matrix; ``matches``: (K, 2) int64
    (keyframe index, live index) with ``match_confidence`` (K,) and change
    ``distances`` (K,); ``changes``: one entry per live object (in order) then one per
    unmatched keyframe object; masks: uint8 0/255 of each view's image size.
    """

    live: Detections
    keyframe: Detections
    S: np.ndarray
    matches: np.ndarray
    match_confidence: np.ndarray
    distances: np.ndarray
    changes: List[ObjectChange]
    live_mask: np.ndarray
    keyframe_mask: np.ndarray
    method: str = ""
    extras: dict = field(default_factory=dict)
    change_scores: Optional[np.ndarray] = None  # (K,) what change_threshold was compared with (d, or p)

    def count(self, status: ChangeStatus) -> int:
        return sum(1 for c in self.changes if c.status == status)
