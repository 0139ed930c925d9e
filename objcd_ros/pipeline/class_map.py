"""Map an external detector's class ids onto the model's categories (rclpy-free).

A yolo_ros / Isaac ROS detector publishes ``vision_msgs/Detection2DArray`` whose
``hypothesis.class_id`` is its own vocabulary: a COCO index ("2") or a name ("car",
"person"). ``ClassMap`` turns those into our category names before the model sees
them. A detection whose class id is not in the map is dropped (``unmapped="drop"``,
the default: the detector knows classes we do not care about) or passed through
unchanged (``unmapped="keep"``); either way it is counted per class id.

Two ways to write a map (the ``class_map`` node parameter):
- a file path ending in .yaml / .yml / .json: ``{class_map: {"2": car, ...}, unmapped: drop}``
  (config/class_map_yolo_coco.yaml is the COCO-80 recipe);
- inline: ``"2=car,9=traffic_light,person=pedestrian"``.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from .frame import ExternalDetections

UNMAPPED_CHOICES = ("drop", "keep")
MAX_ENTRIES = 10000  # a class map is small; a bigger file is not one
MAX_FILE_BYTES = 1 << 20


@dataclass
class ClassMap:
    """``mapping``: their class id (string) -> our category name."""

    mapping: Dict[str, str]
    unmapped: str = "drop"
    unmapped_counts: Counter = field(default_factory=Counter)
    source: str = ""
    unmapped_total: int = 0  # an int beside the Counter: read from another thread (diagnostics) safely

    def __post_init__(self) -> None:
        if self.unmapped not in UNMAPPED_CHOICES:
            raise ValueError(f"class map {self.source}: unmapped must be one of {UNMAPPED_CHOICES}, "
                             f"got {self.unmapped!r}")
        self.mapping = {str(k).strip(): str(v).strip() for k, v in self.mapping.items()}
        bad = [k for k, v in self.mapping.items() if not k or not v]
        if bad:
            raise ValueError(f"class map {self.source}: empty class id or name in entry {bad[0]!r}")

    def check_targets(self, classes: Sequence[str]) -> Optional[str]:
        """A warning naming the mapped-to names that are not model classes (None if all are)."""
        missing = sorted({v for v in self.mapping.values() if v not in classes})
        if not missing:
            return None
        return (f"class map {self.source}: {', '.join(missing)} not among the model's classes "
                f"({', '.join(classes)}); such detections are encoded as {classes[0]!r}")

    def unmapped_ids(self, dets: ExternalDetections) -> List[str]:
        """The class ids of ``dets`` the map does not know (what ``apply`` counts), in order."""
        return [cid for cid in dets.class_names if cid not in self.mapping]

    def count_unmapped(self, ids: List[str]) -> None:
        """Count unmapped class ids (``apply(count=True)`` does it itself)."""
        for cid in ids:
            self.unmapped_counts[cid] += 1
            self.unmapped_total += 1

    def apply(self, dets: ExternalDetections, count: bool = True) -> ExternalDetections:
        """The detections with our class names (unmapped ones dropped or kept, and counted)."""
        names, keep = [], []
        for i, cid in enumerate(dets.class_names):
            ours = self.mapping.get(cid)
            if ours is None:
                if count:
                    self.count_unmapped([cid])
                if self.unmapped == "drop":
                    continue
                ours = cid
            names.append(ours)
            keep.append(i)
        idx = np.asarray(keep, np.int64)
        return ExternalDetections(dets.boxes[idx], names, dets.scores[idx])


def _from_mapping(data: Mapping, source: str) -> ClassMap:
    m = data.get("class_map", data) if isinstance(data, Mapping) else None
    if not isinstance(m, Mapping):
        raise ValueError(f"class map {source}: expected a mapping of class ids to names (key class_map)")
    if len(m) > MAX_ENTRIES:
        raise ValueError(f"class map {source}: {len(m)} entries (more than {MAX_ENTRIES})")
    unmapped = data.get("unmapped", "drop") if "class_map" in data else "drop"
    return ClassMap({str(k): str(v) for k, v in m.items()}, str(unmapped), source=source)


def parse_class_map(text: str) -> Optional[ClassMap]:
    """The ``class_map`` parameter: "" -> None; a .yaml/.yml/.json path; or inline "ID=name,ID=name".
    Every problem is a ValueError naming the file or entry."""
    text = (text or "").strip()
    if not text:
        return None
    if text.lower().endswith((".yaml", ".yml", ".json")):
        path = Path(text)
        if not path.is_file():
            raise ValueError(f"class map file not found: {path}")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ValueError(f"class map file {path} is larger than {MAX_FILE_BYTES} bytes")
        raw = path.read_text()
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(raw)
            else:
                import yaml

                data = yaml.safe_load(raw)
        except Exception as exc:  # yaml.YAMLError / json.JSONDecodeError: one line, no traceback
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"class map file {path}: not valid {path.suffix[1:].upper()}: {first}") from None
        return _from_mapping(data or {}, str(path))
    mapping: Dict[str, str] = {}
    for item in text.split(","):
        if not item.strip():
            continue
        if "=" not in item:
            raise ValueError(f"class_map entry {item.strip()!r} is not ID=name (or give a .yaml file)")
        k, v = item.split("=", 1)
        mapping[k.strip()] = v.strip()
    if len(mapping) > MAX_ENTRIES:
        raise ValueError(f"class_map has {len(mapping)} entries (more than {MAX_ENTRIES})")
    return ClassMap(mapping, source="(inline)")
