"""Map keyframes from a rosbag2 bag (MCAP or sqlite3), read with rosbags (no rclpy).

``read_keyframes(path, image_topic, camera_info_topic, pose_topic, detections_topic,
tolerance_ns)`` yields ``(Frame | None, InputError | None)`` per keyframe image:
companions are paired with the image by header stamp (exact, or nearest within
the tolerance); an empty topic name means "not used".
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Tuple, Union

from .frame import Frame
from .messages import frame_from_msgs, stamp_ns
from .skip import InputError, Skip
from .stamps import StampIndex


def read_keyframes(path: str, image_topic: str, camera_info_topic: str = "", pose_topic: str = "",
                   detections_topic: str = "", tolerance_ns: int = 0
                   ) -> Iterator[Tuple[Optional[Frame], Optional[InputError]]]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"map bag {path} does not exist")
    topics = {"image": image_topic, "info": camera_info_topic, "pose": pose_topic, "dets": detections_topic}
    msgs: Dict[str, List[Tuple[int, Any]]] = {k: [] for k in topics}
    with AnyReader([p], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        by_topic = {v: k for k, v in topics.items() if v}
        conns = [c for c in reader.connections if c.topic in by_topic]
        if not any(c.topic == image_topic for c in conns):
            have = sorted({c.topic for c in reader.connections})
            raise ValueError(f"map bag {path} has no topic {image_topic!r} (topics: {have})")
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            msgs[by_topic[conn.topic]].append((stamp_ns(msg.header), msg))
    index = {k: StampIndex(msgs[k], tolerance_ns) for k in ("info", "pose", "dets")}
    for ns, img in sorted(msgs["image"], key=lambda it: it[0]):
        comp = {k: index[k].find(ns) if topics[k] else None for k in ("info", "pose", "dets")}
        try:
            yield frame_from_msgs(img, comp["info"], comp["pose"], comp["dets"]), None
        except InputError as exc:
            yield None, exc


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
