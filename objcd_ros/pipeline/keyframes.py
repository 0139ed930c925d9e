"""A bounded store of map keyframes, each encoded once, and live-frame association."""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, List, Optional, Tuple

import numpy as np

from .frame import Frame


def keyframe_id_for(frame: Frame) -> str:
    """Default stable id of a keyframe: ``<frame_id>@<sec>.<nanosec>`` of its stamp."""
    return f"{frame.frame_id}@{frame.stamp_ns // 10**9}.{frame.stamp_ns % 10**9:09d}"


@dataclass
class Keyframe:
    """A map keyframe with its cached encodings.

    ``encoded`` is the model's ``EncodedView`` (detections, RoI features, graph),
    made once (again only when the detection settings change: ``encoded_version``);
    ``features`` the F-estimation features, computed on first use and kept.
    ``object_ids[i]`` is the stable map id of keyframe detection i.
    """

    keyframe_id: str
    frame: Frame
    encoded: Any = None
    encoded_version: int = -1
    features: Any = None
    class_names: Optional[List[str]] = None  # per detection (external detections) or None
    object_ids: List[str] = field(default_factory=list)
    ok: bool = True  # like PipelineResult, so add_keyframe's outputs are told apart by .ok

    @property
    def has_pose(self) -> bool:
        return self.frame.pose is not None


def view_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle between the optical axes (z) of two camera poses, degrees."""
    za, zb = T_a[:3, 2], T_b[:3, 2]
    c = float(np.dot(za, zb) / max(np.linalg.norm(za) * np.linalg.norm(zb), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


class KeyframeStore:
    """Bounded keyframe store (oldest evicted first), thread-safe.

    ``associate(frame)``: when the frame and some keyframes have poses, the
    keyframe with the smallest ``distance / max_distance + angle / max_angle``
    among those within both thresholds (None when none is); otherwise the most
    recently added keyframe. Adding a keyframe with an existing id replaces it.
    """

    def __init__(self, capacity: int = 50, max_distance_m: float = 10.0, max_angle_deg: float = 45.0) -> None:
        if capacity < 1:
            raise ValueError(f"keyframe capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.max_distance_m = float(max_distance_m)
        self.max_angle_deg = float(max_angle_deg)
        self._kfs: "OrderedDict[str, Keyframe]" = OrderedDict()
        self._lock = threading.Lock()
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._kfs)

    def keyframes(self) -> List[Keyframe]:
        with self._lock:
            return list(self._kfs.values())

    def get(self, keyframe_id: str) -> Optional[Keyframe]:
        return self._kfs.get(keyframe_id)

    def add(self, kf: Keyframe) -> None:
        with self._lock:
            self._kfs.pop(kf.keyframe_id, None)
            self._kfs[kf.keyframe_id] = kf
            while len(self._kfs) > self.capacity:
                self._kfs.popitem(last=False)
                self.evicted += 1

    def clear(self) -> None:
        with self._lock:
            self._kfs.clear()

    def associate(self, frame: Frame) -> Tuple[Optional[Keyframe], str]:
        """(keyframe, how) with how in "pose", "latest"; (None, reason text) when none fits."""
        with self._lock:
            kfs = list(self._kfs.values())
        if not kfs:
            return None, "the keyframe store is empty"
        posed = [k for k in kfs if k.has_pose]
        if frame.pose is None or not posed:
            return kfs[-1], "latest"
        best, best_score, nearest = None, math.inf, (math.inf, math.inf)
        p = frame.pose[:3, 3]
        for k in posed:
            d = float(np.linalg.norm(k.frame.pose[:3, 3] - p))
            a = view_angle_deg(k.frame.pose, frame.pose)
            if d < nearest[0]:
                nearest = (d, a)
            if d <= self.max_distance_m and a <= self.max_angle_deg:
                score = d / max(self.max_distance_m, 1e-9) + a / max(self.max_angle_deg, 1e-9)
                if score < best_score:
                    best, best_score = k, score
        if best is None:
            return None, (f"no keyframe within {self.max_distance_m:g} m and {self.max_angle_deg:g} deg "
                          f"(nearest: {nearest[0]:.1f} m, {nearest[1]:.0f} deg)")
        return best, "pose"
