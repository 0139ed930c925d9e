"""Map keyframes from a rosbag2 bag (MCAP or sqlite3), read with rosbags (no rclpy).

``read_keyframes(path, image_topic, camera_info_topic, pose_topic, detections_topic,
tolerance_ns)`` yields ``(Frame | None, InputError | None)`` per keyframe image:
companions are paired with the image by header stamp (exact, or nearest within
the tolerance); an empty topic name means "not used".
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

from .frame import Frame
from .messages import frame_from_msgs, stamp_ns
from .skip import InputError


def _nearest(items: List[Tuple[int, Any]], stamp: int, tol: int) -> Optional[Any]:
    best = min(items, key=lambda it: abs(it[0] - stamp), default=None)
    return None if best is None or abs(best[0] - stamp) > tol else best[1]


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
    for ns, img in sorted(msgs["image"], key=lambda it: it[0]):
        comp = {k: _nearest(msgs[k], ns, tolerance_ns) if topics[k] else None for k in ("info", "pose", "dets")}
        try:
            yield frame_from_msgs(img, comp["info"], comp["pose"], comp["dets"]), None
        except InputError as exc:
            yield None, exc
