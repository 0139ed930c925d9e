"""The change report for map maintainers: per-object records with temporal voting (no rclpy).

Input: one ``FrameChanges`` per processed live frame (from pipeline results or from
decoded ``objcd_msgs/ObjectChangeArray`` messages, rosbags or rclpy, duck-typed).
Output: JSON Lines. Line 1 is a header (``"record": "header"``: sources, voting
parameters); then one record per map object (a keyframe object, identified by its
``map_object_id``) and per new object (live objects seen as APPEARED, linked across
frames by a same-category IoU tracker) with its category, keyframe box, status,
observations, agreements, first and last stamps and the frames it was seen in.

Voting: every observation of an object votes with its status, except OUT_OF_VIEW
(the car looked elsewhere) and UNKNOWN, which are counted but do not vote. An
object's status is confirmed when at least ``k`` of its last ``n`` votes agree;
otherwise it is reported as UNCONFIRMED with its votes. A confirmed CHANGED,
DISAPPEARED or APPEARED object is a change.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional

from .jsonl import json_lines

MAX_RECORD_BYTES = 1 << 20  # one report line (a record is ~0.5 kB; the header holds the run's parameters)
NON_VOTING = ("OUT_OF_VIEW", "UNKNOWN")
CHANGE_STATUSES = ("CHANGED", "DISAPPEARED", "APPEARED")
STATUS_NAMES = ("UNKNOWN", "UNCHANGED", "CHANGED", "APPEARED", "DISAPPEARED", "OUT_OF_VIEW")


@dataclass
class ChangeEntry:
    """One object of one frame (one ObjectChange)."""

    status: str
    live_index: int = -1
    keyframe_index: int = -1
    live_box: Optional[list[float]] = None  # xyxy pixels
    keyframe_box: Optional[list[float]] = None
    live_class: str = ""
    keyframe_class: str = ""
    confidence: float = 0.0
    distance: float = -1.0
    map_object_id: str = ""


@dataclass
class FrameChanges:
    """The changes of one processed live frame."""

    stamp_ns: int
    frame_id: str = ""
    keyframe_stamp_ns: int = 0
    map_keyframe_id: str = ""
    changes: list[ChangeEntry] = field(default_factory=list)


# ----------------------------------------------------------------------------- from messages
def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def _status_names(change: Any) -> dict[int, str]:
    """Status value -> name from the message class constants (works for rosbags and rclpy)."""
    cls = type(change)
    return {int(getattr(cls, n)): n for n in STATUS_NAMES if isinstance(getattr(cls, n, None), int)}


def _det(d: Any) -> tuple[Optional[list[float]], str]:
    """(xyxy box or None, class name) of a vision_msgs/Detection2D; an empty detection gives (None, '')."""
    cls = d.results[0].hypothesis.class_id if len(d.results) else ""
    sx, sy = float(d.bbox.size_x), float(d.bbox.size_y)
    if sx <= 0 and sy <= 0 and not cls:
        return None, ""
    cx, cy = float(d.bbox.center.position.x), float(d.bbox.center.position.y)
    return [cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2], cls


def frame_from_msg(msg: Any) -> FrameChanges:
    """``FrameChanges`` of an ObjectChangeArray (rosbags or rclpy message; old or new revision)."""
    if hasattr(msg, "keyframe_header"):
        kstamp, kid = _ns(msg.keyframe_header.stamp), str(getattr(msg, "map_keyframe_id", ""))
    else:  # first revision: keyframe_id + keyframe_stamp
        kstamp, kid = _ns(msg.keyframe_stamp), str(msg.keyframe_id)
    out = FrameChanges(_ns(msg.header.stamp), msg.header.frame_id, kstamp, kid)
    names: dict[int, str] = {}
    for c in msg.changes:
        names = names or _status_names(c)
        lb, lc = _det(c.live)
        kb, kc = _det(c.keyframe)
        dist = float(c.change_distance)
        out.changes.append(ChangeEntry(
            status=names.get(int(c.status), f"STATUS_{int(c.status)}"), live_index=int(c.live_index),
            keyframe_index=int(c.keyframe_index), live_box=lb, keyframe_box=kb, live_class=lc, keyframe_class=kc,
            confidence=float(c.match_confidence), distance=dist if dist == dist else -1.0,
            map_object_id=str(getattr(c, "map_object_id", ""))))
    return out


# ----------------------------------------------------------------------------- voting
def iou(a: list[float], b: list[float]) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def vote(statuses: list[str], k: int, n: int) -> tuple[Optional[str], int]:
    """(status confirmed by >= k of the last n votes or None, how many of those agree).

    A tie for the most votes confirms nothing (possible when k <= n / 2): which status
    won must not depend on the order the votes arrived in."""
    votes = [s for s in statuses if s not in NON_VOTING][-n:]
    if not votes:
        return None, 0
    top = Counter(votes).most_common(2)
    best, count = top[0]
    tied = len(top) > 1 and top[1][1] == count
    return (best if count >= k and not tied else None), count


@dataclass
class _Object:
    record: str  # map_object | new_object
    id: str
    category: str
    map_keyframe_id: str = ""
    keyframe_stamp_ns: int = 0
    keyframe_box: Optional[list[float]] = None
    frames: list[dict] = field(default_factory=list)
    last_box: Optional[list[float]] = None
    last_frame: int = -1


class ReportBuilder:
    """Accumulates frames and votes per object; ``records()`` gives the JSON-ready report."""

    def __init__(self, k: int = 3, n: int = 5, track_iou: float = 0.3, max_gap: int = 3) -> None:
        if not (1 <= k <= n):
            raise ValueError(f"voting needs 1 <= k <= n, got k={k}, n={n}")
        self.k, self.n, self.track_iou, self.max_gap = k, n, track_iou, max_gap
        self.objects: dict[str, _Object] = {}
        self.frames = 0
        self._new = 0

    def add(self, fr: FrameChanges) -> None:
        idx = self.frames
        self.frames += 1
        appeared = []
        for c in fr.changes:
            has_key = c.keyframe_index >= 0 or bool(c.map_object_id)
            if has_key:
                oid = c.map_object_id or f"{fr.map_keyframe_id or fr.keyframe_stamp_ns}#{c.keyframe_index}"
                obj = self.objects.get(oid)
                if obj is None:
                    obj = self.objects[oid] = _Object("map_object", oid, c.keyframe_class or c.live_class,
                                                      fr.map_keyframe_id, fr.keyframe_stamp_ns, c.keyframe_box)
                self._observe(obj, fr, c, idx)
            elif c.live_box is not None:
                appeared.append(c)
        # new objects: greedy same-category IoU association with live tracks seen recently
        tracks = [o for o in self.objects.values() if o.record == "new_object" and idx - o.last_frame <= self.max_gap]
        pairs = sorted(((iou(c.live_box, t.last_box), i, t.id) for i, c in enumerate(appeared) for t in tracks
                        if t.category == c.live_class and t.last_frame < idx), reverse=True)
        used_c, used_t = set(), set()
        for score, i, tid in pairs:
            if score < self.track_iou or i in used_c or tid in used_t:
                continue
            used_c.add(i)
            used_t.add(tid)
            self._observe(self.objects[tid], fr, appeared[i], idx)
        for i, c in enumerate(appeared):
            if i not in used_c:
                self._new += 1
                obj = self.objects[f"new-{self._new}"] = _Object("new_object", f"new-{self._new}", c.live_class)
                self._observe(obj, fr, c, idx)

    @staticmethod
    def _observe(obj: _Object, fr: FrameChanges, c: ChangeEntry, idx: int) -> None:
        obj.frames.append({"stamp_ns": fr.stamp_ns, "status": c.status, "live_index": c.live_index,
                           "keyframe_index": c.keyframe_index, "live_box": _r(c.live_box),
                           "confidence": round(c.confidence, 4), "distance": round(c.distance, 5)})
        if c.live_box is not None:
            obj.last_box = c.live_box
        obj.last_frame = idx

    def records(self) -> list[dict[str, Any]]:
        out = []
        for obj in self.objects.values():
            statuses = [f["status"] for f in obj.frames]
            status, agree = vote(statuses, self.k, self.n)
            votes = Counter(s for s in statuses if s not in NON_VOTING)
            rec = {"record": obj.record, "id": obj.id, "category": obj.category,
                   "map_keyframe_id": obj.map_keyframe_id, "keyframe_stamp_ns": obj.keyframe_stamp_ns,
                   "keyframe_box": _r(obj.keyframe_box),
                   "status": status or "UNCONFIRMED", "confirmed": status is not None,
                   "change": status in CHANGE_STATUSES,
                   "observations": sum(votes.values()), "agreements": agree,
                   "votes": dict(sorted(votes.items())),
                   "out_of_view": sum(1 for s in statuses if s == "OUT_OF_VIEW"),
                   "first_stamp_ns": obj.frames[0]["stamp_ns"], "last_stamp_ns": obj.frames[-1]["stamp_ns"],
                   "frames": obj.frames}
            out.append(rec)
        out.sort(key=lambda r: (r["record"], r["first_stamp_ns"], r["id"]))
        return out


def _r(box: Optional[list[float]]) -> Optional[list[float]]:
    return None if box is None else [round(float(v), 1) for v in box]


def build_report(frames: Iterable[FrameChanges], k: int = 3, n: int = 5, **kw) -> list[dict[str, Any]]:
    rb = ReportBuilder(k, n, **kw)
    for fr in frames:
        rb.add(fr)
    return rb.records()


def write_report(path: str | Path, records: list[dict[str, Any]], header: dict[str, Any]) -> None:
    """JSON Lines: the header line, then one line per object."""
    with open(path, "w") as fh:
        fh.write(json.dumps({"record": "header", **header}) + "\n")
        for r in records:
            fh.write(json.dumps(r) + "\n")


def read_report(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(header, object records) of a report file (ValueError with the line number when malformed, a
    line longer than ``MAX_RECORD_BYTES`` or a file larger than ``jsonl.MAX_FILE_BYTES`` included)."""
    header: dict[str, Any] = {}
    records = []
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such report")
    for i, r in json_lines(p, MAX_RECORD_BYTES):  # bounded: a line, the file (docs/robustness.md)
        if not isinstance(r, dict) or "record" not in r:
            raise ValueError(f"{p}:{i}: not a report record (no 'record' field)")
        if r["record"] == "header":
            header = r
        else:
            problem = record_problem(r)
            if problem:
                raise ValueError(f"{p}:{i}: {problem}")
            records.append(r)
    return header, records


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_box(v: Any) -> bool:
    return v is None or (isinstance(v, list) and len(v) == 4
                         and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v))


_RECORD_FIELDS: dict[str, tuple[str, Any]] = {
    "id": ("a string", lambda v: isinstance(v, str)),
    "category": ("a string", lambda v: isinstance(v, str)),
    "status": ("a string", lambda v: isinstance(v, str)),
    "confirmed": ("true or false", lambda v: isinstance(v, bool)),
    "change": ("true or false", lambda v: isinstance(v, bool)),
    "observations": ("an integer", _is_int),
    "agreements": ("an integer", _is_int),
    "first_stamp_ns": ("an integer", _is_int),
    "last_stamp_ns": ("an integer", _is_int),
    "keyframe_stamp_ns": ("an integer", _is_int),
    "keyframe_box": ("null or 4 numbers", _is_box),
    "frames": ("a non-empty list", lambda v: isinstance(v, list) and len(v) > 0),
}
_FRAME_FIELDS: dict[str, tuple[str, Any]] = {
    "stamp_ns": ("an integer", _is_int),
    "status": ("a string", lambda v: isinstance(v, str)),
    "live_box": ("null or 4 numbers", _is_box),
}


def record_problem(r: dict[str, Any]) -> Optional[str]:
    """'field: message' for the first field of an object record that the report readers
    (summary, contact sheets, evaluation) cannot use; None when the record is usable."""
    if r["record"] not in ("map_object", "new_object"):
        return f"record: must be header, map_object or new_object, got {r['record']!r}"
    problem = _fields_problem(r, _RECORD_FIELDS, "")
    if problem:
        return problem
    for j, f in enumerate(r["frames"]):
        if not isinstance(f, dict):
            return f"frames[{j}]: must be an object"
        problem = _fields_problem(f, _FRAME_FIELDS, f"frames[{j}].")
        if problem:
            return problem
    return None


def _fields_problem(obj: dict[str, Any], fields: dict[str, Any], prefix: str) -> Optional[str]:
    """'PREFIXfield: message' for the first of ``fields`` (name -> (what, check)) that
    ``obj`` lacks or fails; None when all are usable."""
    for name, (what, ok) in fields.items():
        if name not in obj:
            return f"{prefix}{name}: missing"
        if not ok(obj[name]):
            return f"{prefix}{name}: must be {what}, got {json.dumps(obj[name])[:40]}"
    return None


# ----------------------------------------------------------------------------- ground truth
def evaluate(records: list[dict[str, Any]], gt: dict[str, Any], min_iou: float = 0.5) -> dict[str, Any]:
    """Confirmed changes against a synth-bag ground truth: precision / recall over object instances.

    A map-object record is the ground-truth instance whose keyframe box (same keyframe
    stamp) overlaps its keyframe box best (IoU >= min_iou); a new object the instance
    whose live box overlaps its last live box best in that frame. ``change`` counts a
    hit when both say "changed" in any way; ``status`` also needs the same status. With
    several drives in the ground truth, the drive holding the records' stamps is scored.
    """
    from ..data.ground_truth import for_stamps

    gt = for_stamps(gt, (f["stamp_ns"] for r in records for f in r.get("frames", [])))
    keys = {k["stamp_ns"]: k["objects"] for k in gt["keyframes"]}
    frames = {f["stamp_ns"]: f["objects"] for f in gt["frames"]}
    status_of: dict[int, str] = {}
    for objs in frames.values():
        for o in objs:
            status_of[int(o["id"])] = o["status"]
    truth = {i for i, s in status_of.items() if s != "UNCHANGED"}

    def gt_id(rec: dict[str, Any]) -> Optional[int]:
        if rec["record"] == "map_object" and rec.get("keyframe_box"):
            cands = [(iou(rec["keyframe_box"], o["box"]), o["id"]) for o in keys.get(rec["keyframe_stamp_ns"], [])]
        else:
            last = next((f for f in reversed(rec["frames"]) if f.get("live_box")), None)
            if last is None:
                return None
            cands = [(iou(last["live_box"], o["box_live"]), o["id"]) for o in frames.get(last["stamp_ns"], [])
                     if o.get("box_live")]
        best = max(cands, default=(0.0, None))
        return int(best[1]) if best[0] >= min_iou else None

    preds = [r for r in records if r.get("change")]
    hits_change, hits_status, found, found_status, rows = 0, 0, set(), set(), []
    for r in preds:
        gid = gt_id(r)
        g = status_of.get(gid) if gid is not None else None
        ok = g is not None and g != "UNCHANGED"
        hits_change += ok
        hits_status += g == r["status"]
        if ok:
            found.add(gid)
        if g == r["status"]:
            found_status.add(gid)
        rows.append({"id": r["id"], "status": r["status"], "category": r["category"], "gt_id": gid,
                     "gt_status": g, "correct": ok})
    n_pred = len(preds)
    return {"predicted_changes": n_pred, "true_changes": len(truth),
            "precision": hits_change / n_pred if n_pred else None,
            "recall": len(found) / len(truth) if truth else None,
            "status_precision": hits_status / n_pred if n_pred else None,
            "status_recall": len(found_status) / len(truth) if truth else None,
            "truth_by_status": dict(Counter(status_of[i] for i in truth)), "rows": rows}


def frames_from_bag(bag: str | Path, topic: str = "/changes") -> tuple[list[FrameChanges], Optional[str]]:
    """FrameChanges of every ObjectChangeArray on ``topic`` of a bag (rosbags, no rclpy), in stamp order,
    and the reader's problem line (None for an intact bag)."""
    from ..bags.reader import BagReader

    out = []
    with BagReader(bag, [topic]) as r:
        for m in r.messages():
            try:
                out.append(frame_from_msg(r.deserialize(m)))
            except ValueError:
                continue
        problem = r.problem
    out.sort(key=lambda f: f.stamp_ns)
    return out, problem
