"""Camera frames and map keyframes from a rosbag2 bag (MCAP or sqlite3), no rclpy.

``BagFrames``: one camera's images streamed with the damage-tolerant ``bags.reader``,
each paired with its companions (camera_info, pose, detections; "" = not used) by
header stamp (``stamps``: exact, or nearest within the tolerance) -> Frame or the
reason it cannot be one. ``read_keyframes(path, image_topic, camera_info_topic,
pose_topic, detections_topic, tolerance_ns, problems, max_pixels, max_chunk_bytes)`` yields a ``Frame`` or a ``Skip`` per
keyframe image; ``load_keyframes(pipe, keyframes, warn)`` adds them to a pipeline
(skips counted, the keyframe-capacity warning once). The node's map bag and offline
replay both read bags this way.
"""
from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Union

from ..bags.reader import DEFAULT_MAX_CHUNK_BYTES, BagReader, LostMessage
from .frame import Frame
from .messages import MAX_PIXELS, frame_from_msgs, stamp_ns
from .skip import InputError, Skip, SkipReason
from .stamps import StampIndex


def _companions(path: str, topics: List[str], tol_ns: int, problems: List[str],
                max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES) -> Dict[str, StampIndex]:
    """Small per-frame messages (camera_info, pose, detections) of a bag, by topic."""
    topics = [t for t in topics if t]
    out: Dict[str, List[tuple[int, Any]]] = {t: [] for t in topics}
    if not topics:
        return {}
    with BagReader(path, topics, max_chunk_bytes) as r:
        for m in r.messages():
            try:
                msg = r.deserialize(m)
                out[m.topic].append((stamp_ns(msg.header), msg))
            except (ValueError, AttributeError) as exc:
                problems.append(f"{path}: {exc}")
        if r.problem:
            problems.append(r.problem)
    return {t: StampIndex(v, tol_ns) for t, v in out.items() if v}


class BagFrames:
    """Frames of one camera in a bag (the node's map bag, replay's map and drive): images
    streamed with the damage-tolerant reader, companions (topic "" = not used) paired by
    header stamp (``stamps``); what the reader could not read is added to ``problems``."""

    def __init__(self, path: str, image: str, info: str = "", pose: str = "", dets: str = "",
                 tolerance_ns: int = 0, problems: Optional[List[str]] = None, required: tuple = (),
                 max_pixels: int = MAX_PIXELS, max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
                 notes: Optional[List[str]] = None) -> None:
        self.path, self.image_topic, self.required = path, image, set(required)
        self.notes: List[str] = [] if notes is None else notes  # worked around by the reader, nothing lost
        self.problems: List[str] = [] if problems is None else problems
        self.info_t, self.pose_t, self.dets_t = info, pose, dets
        self.max_pixels = max_pixels
        self.comp = _companions(path, [info, pose, dets], int(tolerance_ns), self.problems, max_chunk_bytes)
        self.reader = BagReader(path, [image], max_chunk_bytes)
        if image not in self.reader.topics:
            self.reader.close()
            have = ", ".join(sorted(BagReader(path, None, max_chunk_bytes).topics)) or "none"
            raise ValueError(f"{path}: no image topic {image} (topics: {have})")
        self.count = self.reader.topics[image].count

    def frames(self):
        """(stamp_ns, Frame or (SkipReason, detail), image message or None) per image message."""
        for m in self.reader.messages(lost=True):
            if isinstance(m, LostMessage):  # in a bad MCAP chunk: counted and logged, never used
                yield m.timestamp, (SkipReason.BAD_CHUNK, m.why), None
                continue
            try:
                img = self.reader.deserialize(m)
                ns = stamp_ns(img.header)
            except (ValueError, AttributeError) as exc:
                yield m.timestamp, (SkipReason.BAD_IMAGE, str(exc)), None
                continue
            # like the node's synchroniser: a companion found by stamp is used, a missing one is
            # left out (the frame goes on without it) unless it is required (external detections)
            parts = {}
            missing = []
            for key, topic in (("camera_info", self.info_t), ("pose", self.pose_t), ("detections", self.dets_t)):
                if not topic:
                    continue
                parts[key] = self.comp[topic].find(ns) if topic in self.comp else None
                if parts[key] is None and key in self.required:
                    missing.append(topic)
            if missing:
                yield ns, (SkipReason.UNPAIRED, f"no {', '.join(missing)} within the sync tolerance"), img
                continue
            try:
                yield ns, frame_from_msgs(img, parts.get("camera_info"), parts.get("pose"),
                                          parts.get("detections"), self.max_pixels), img
            except InputError as exc:
                yield ns, (exc.reason, str(exc)), img
            except ValueError as exc:  # Frame checks
                yield ns, (SkipReason.BAD_IMAGE, str(exc)), img
        if self.reader.problem:
            self.problems.append(self.reader.problem)
        self.notes.extend(n for n in self.reader.notes if n not in self.notes)
        self.reader.close()


def read_keyframes(path: str, image_topic: str, camera_info_topic: str = "", pose_topic: str = "",
                   detections_topic: str = "", tolerance_ns: int = 0, problems: Optional[List[str]] = None,
                   max_pixels: int = MAX_PIXELS, max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
                   notes: Optional[List[str]] = None) -> Iterator[Union[Frame, Skip]]:
    """The map keyframes of a bag: a ``Frame`` per image, or the ``Skip`` saying why an image
    cannot be one (``load_keyframes`` takes either); unreadable parts go to ``problems``."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"map bag {path} does not exist")
    src = BagFrames(path, image_topic, camera_info_topic, pose_topic, detections_topic, tolerance_ns, problems,
                    max_pixels=max_pixels, max_chunk_bytes=max_chunk_bytes, notes=notes)
    for ns, fr, _ in src.frames():
        yield Skip(ns, "", *fr) if isinstance(fr, tuple) else fr


@dataclass
class KeyframeLoad:
    """What loading a run of map keyframes gave: loaded, skipped by reason, evicted."""

    loaded: int = 0
    skipped: Counter = field(default_factory=Counter)  # SkipReason value -> count
    evicted: int = 0  # of the pipeline's keyframes, dropped (oldest first) beyond its capacity


def load_keyframes(pipe: Any, keyframes: Iterable[Union[Frame, InputError, Skip]],
                   warn: Callable[[str], None], warn_skips: bool = True) -> KeyframeLoad:
    """Add map keyframes to ``pipe`` (the node and replay alike): each item a ``Frame``, or
    the ``InputError`` / ``Skip`` that a keyframe could not become. Every skip is counted
    (and ``warn``-ed with ``warn_skips``); reaching the keyframe capacity is warned once."""
    out = KeyframeLoad()
    for item in keyframes:
        res = pipe.add_keyframe(item) if isinstance(item, Frame) else item
        if isinstance(res, (InputError, Skip)):
            out.skipped[res.reason.value] += 1
            detail = res.detail if isinstance(res, Skip) else str(res)
            if warn_skips:
                warn(f"keyframe skipped: {res.reason.value}: {detail}")
            continue
        out.loaded += 1
        text = pipe.eviction_warning()
        if text:
            warn(text)
    out.evicted = pipe.store.evicted
    return out
