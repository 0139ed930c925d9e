"""Map keyframes from a rosbag2 bag (MCAP or sqlite3), read with the damage-tolerant ``BagReader`` (no rclpy).

``read_keyframes(path, image_topic, camera_info_topic, pose_topic, detections_topic,
tolerance_ns, max_pixels, max_chunk_bytes, problems)`` yields ``(Frame | None, InputError | None)``
per keyframe image, in bag order: companions are paired with the image by header stamp (exact,
or nearest within the tolerance); an empty topic name means "not used". Images are streamed
(companions, small, are read first). A damaged bag gives the keyframes it could read: an image of
a bad MCAP chunk is an ``InputError`` (``bad_chunk``), and the reader's one-line account of the
damage (naming the file) is appended to ``problems``.
"""
from __future__ import annotations

import bisect
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

from ..bags.reader import DEFAULT_MAX_CHUNK_BYTES, BagReader, LostMessage
from .frame import Frame
from .messages import MAX_PIXELS, frame_from_msgs, stamp_ns
from .skip import InputError, SkipReason


def _nearest(stamps: List[int], items: List[Any], stamp: int, tol: int) -> Optional[Any]:
    i = bisect.bisect_left(stamps, stamp)
    near = [j for j in (i - 1, i) if 0 <= j < len(stamps) and abs(stamps[j] - stamp) <= tol]
    return items[min(near, key=lambda j: abs(stamps[j] - stamp))] if near else None


def _companions(path: Path, topics: List[str], max_chunk_bytes: int,
                problems: List[str]) -> Dict[str, Tuple[List[int], List[Any]]]:
    topics = [t for t in topics if t]
    if not topics:
        return {}
    found: Dict[str, List[Tuple[int, Any]]] = {t: [] for t in topics}
    with BagReader(path, topics, max_chunk_bytes) as r:
        for m in r.messages():
            try:
                msg = r.deserialize(m)
                found[m.topic].append((stamp_ns(msg.header), msg))
            except (ValueError, AttributeError) as exc:
                problems.append(f"map bag {path}: {exc}")
        if r.problem:
            problems.append(r.problem)
    out = {}
    for t, items in found.items():
        items.sort(key=lambda it: it[0])
        out[t] = ([s for s, _ in items], [m for _, m in items])
    return out


def read_keyframes(path: str, image_topic: str, camera_info_topic: str = "", pose_topic: str = "",
                   detections_topic: str = "", tolerance_ns: int = 0, max_pixels: int = MAX_PIXELS,
                   max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES, problems: Optional[List[str]] = None
                   ) -> Iterator[Tuple[Optional[Frame], Optional[InputError]]]:
    """Keyframes of a map bag (see the module docstring); ``problems`` receives what was lost."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"map bag {path} does not exist")
    problems = [] if problems is None else problems
    reader = BagReader(p, [image_topic], max_chunk_bytes)
    if image_topic not in reader.topics:
        reader.close()
        have = sorted(BagReader(p, None, max_chunk_bytes).topics)
        raise ValueError(f"map bag {path} has no topic {image_topic!r} (topics: {have})")
    companions = _companions(p, [camera_info_topic, pose_topic, detections_topic], max_chunk_bytes, problems)
    names = {"info": camera_info_topic, "pose": pose_topic, "dets": detections_topic}
    with reader:
        for m in reader.messages(lost=True):
            if isinstance(m, LostMessage):
                yield None, InputError(SkipReason.BAD_CHUNK, m.why)
                continue
            try:
                img = reader.deserialize(m)
                ns = stamp_ns(img.header)
            except (ValueError, AttributeError) as exc:
                yield None, InputError(SkipReason.BAD_IMAGE, str(exc))
                continue
            comp = {k: _nearest(*companions[t], ns, tolerance_ns) if t in companions else None
                    for k, t in names.items()}
            try:
                yield frame_from_msgs(img, comp["info"], comp["pose"], comp["dets"], max_pixels), None
            except InputError as exc:
                yield None, exc
            except ValueError as exc:  # Frame checks
                yield None, InputError(SkipReason.BAD_IMAGE, str(exc))
        if reader.problem:
            problems.append(reader.problem)
