"""A bounded store of map keyframes, each encoded once, and live-frame association."""
from __future__ import annotations

import hashlib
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
    features_key: Any = None  # the estimation settings the cached features were made with
    class_names: Optional[List[str]] = None  # per detection (external detections) or None
    object_ids: List[str] = field(default_factory=list)
    ok: bool = True  # like PipelineResult, so add_keyframe's outputs are told apart by .ok
    digest: str = ""  # content_digest(frame): a re-sent identical keyframe is not encoded again
    reused: bool = False  # add_keyframe returned the stored, already encoded keyframe

    @property
    def has_pose(self) -> bool:
        return self.frame.pose is not None


def content_digest(frame: Frame) -> str:
    """A hash of everything a keyframe's encoding depends on (image, K, pose, detections)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((frame.image.shape, frame.frame_id, frame.stamp_ns)).encode())
    h.update(np.ascontiguousarray(frame.image).data)
    for a in (frame.K, frame.pose):
        h.update(b"-" if a is None else np.ascontiguousarray(a, np.float64).tobytes())
    d = frame.detections
    if d is not None:
        h.update(d.boxes.tobytes() + d.scores.tobytes() + "\x00".join(d.class_names).encode())
    return h.hexdigest()


def _nbytes(obj: Any, depth: int = 0) -> int:
    """Bytes of the arrays / tensors held by ``obj`` (dataclasses, lists, dicts walked 3 deep)."""
    if obj is None or depth > 3:
        return 0
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if hasattr(obj, "element_size") and hasattr(obj, "nelement"):  # a torch tensor
        return int(obj.element_size() * obj.nelement())
    if isinstance(obj, dict):
        return sum(_nbytes(v, depth + 1) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(v, depth + 1) for v in obj)
    if hasattr(obj, "__dict__"):
        return sum(_nbytes(v, depth + 1) for v in vars(obj).values())
    return 0


def keyframe_nbytes(kf: Keyframe) -> int:
    """Memory a stored keyframe holds: its image, its encoding, its F-estimation features."""
    return _nbytes(kf.frame.image) + _nbytes(kf.encoded) + _nbytes(kf.features)


def view_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle between the optical axes (z) of two camera poses, degrees."""
    za, zb = T_a[:3, 2], T_b[:3, 2]
    c = float(np.dot(za, zb) / max(np.linalg.norm(za) * np.linalg.norm(zb), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


class KeyframeStore:
    """Bounded keyframe store (oldest evicted first), thread-safe.

    Bounded twice: at most ``capacity`` keyframes and at most ``max_bytes`` of
    memory (``keyframe_nbytes``: image + encoding + features; 0 = no byte limit),
    whichever is reached first; ``nbytes`` is what the store holds now.

    ``associate(frame)``: when the frame and some keyframes have poses, the
    keyframe with the smallest ``distance / max_distance + angle / max_angle``
    among those within both thresholds (None when none is); otherwise the most
    recently added keyframe. Adding a keyframe with an existing id replaces it.
    """

    def __init__(self, capacity: int = 50, max_distance_m: float = 10.0, max_angle_deg: float = 45.0,
                 max_bytes: int = 0) -> None:
        if capacity < 1:
            raise ValueError(f"keyframe capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.max_distance_m = float(max_distance_m)
        self.max_angle_deg = float(max_angle_deg)
        self._kfs: "OrderedDict[str, Keyframe]" = OrderedDict()
        self._lock = threading.Lock()
        self.evicted = 0
        self.max_bytes = int(max_bytes)
        self._sizes: dict = {}  # keyframe_id -> bytes counted
        self.nbytes = 0

    def __len__(self) -> int:
        return len(self._kfs)

    def keyframes(self) -> List[Keyframe]:
        with self._lock:
            return list(self._kfs.values())

    def get(self, keyframe_id: str) -> Optional[Keyframe]:
        return self._kfs.get(keyframe_id)

    def add(self, kf: Keyframe) -> None:
        with self._lock:
            if self._kfs.pop(kf.keyframe_id, None) is not None:
                self.nbytes -= self._sizes.pop(kf.keyframe_id, 0)
            self._kfs[kf.keyframe_id] = kf
            self._sizes[kf.keyframe_id] = size = keyframe_nbytes(kf)
            self.nbytes += size
            self._evict()

    def recount(self, kf: Keyframe) -> None:
        """Count a stored keyframe's memory again (its features were computed later)."""
        with self._lock:
            if kf.keyframe_id in self._kfs:
                size = keyframe_nbytes(kf)
                self.nbytes += size - self._sizes.get(kf.keyframe_id, 0)
                self._sizes[kf.keyframe_id] = size
                self._evict()

    def _evict(self) -> None:
        while len(self._kfs) > self.capacity or (self.max_bytes and self.nbytes > self.max_bytes
                                                 and len(self._kfs) > 1):
            kid, _ = self._kfs.popitem(last=False)
            self.nbytes -= self._sizes.pop(kid, 0)
            self.evicted += 1

    def clear(self) -> None:
        with self._lock:
            self._kfs.clear()
            self._sizes.clear()
            self.nbytes = 0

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
