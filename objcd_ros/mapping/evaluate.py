"""``objcd map eval``: score an object map against a synth-bag ground truth, per physical object.

Input: landmark records in the jsonl export schema (``id``, ``category``, ``position``
[x, y, z] or null when tentative, ``status``, ``confidence``, ``observations``: a list of
``{"source": "map"|"drive", "stamp_ns", "box", "category"}``), from MAP.db
(``objcd_ros.mapping.export.iter_records``) or an export .jsonl file.

Association (a landmark to at most one ground-truth object):

1. every observation votes for the ground-truth object whose box in the same image
   (a keyframe for ``source: map``, a drive frame for ``source: drive``, by ``stamp_ns``;
   below-threshold ``ignored`` boxes count too) overlaps it best, if that IoU >= ``min_iou``
   (0.5); observations in no ground-truth image or on no box do not vote;
2. the landmark belongs to the object with the most votes; a tie goes to the tied object
   nearest to the landmark's position (its map-epoch centre), then to the lower id;
3. a landmark without a vote is unmatched ("on no object").

Scoring, per physical object. A confirmed change is a landmark with status CHANGED,
APPEARED or DISAPPEARED (UNCHANGED and UNOBSERVED are not). An object's change is found
when at least one of its landmarks is a confirmed change; every further change on the same
object, every change on an unchanged object and every unmatched change is a false change:

- ``any change``: precision = found changed objects / confirmed changes, recall = found
  changed objects / changed objects in scope;
- ``exact status``: as above, but an object counts as found only when its representative
  change landmark (most votes, then most observations, then lower id) has its true status.

Recall is over the changed objects in scope: those visible (``visibility``, the place of an
absent object included) in at least one keyframe or in at least one frame of the scored
drives (those whose frame stamps occur in the landmarks' drive observations; the first drive
when none). A found change on an object out of scope (only below-threshold boxes) is right
for precision and not part of recall. Changed objects whose change could be seen at all
(visible in a keyframe and in a scored drive frame) give a second recall, ``decidable``.

Confusion: per object in scope, its true status against its predicted status: the
representative change landmark's status if any, else the status of its most-voted landmark,
else ``missing``; unmatched landmarks and duplicates (landmarks beyond the first on an
object) are counted by status beside it.

Position error: per object, the distance between the most-voted landmark with a position
and the object's centre (the epoch where most of its votes come from: map observations the
map-epoch geometry, drive ones the drive epoch's), median and 90th percentile (numpy's
linear percentile), also over the objects with a box in at least 3 keyframes.
"""
from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional

import numpy as np

STATUSES = ("UNCHANGED", "CHANGED", "APPEARED", "DISAPPEARED", "UNOBSERVED")
CHANGES = ("CHANGED", "APPEARED", "DISAPPEARED")
TRUE_STATUSES = ("UNCHANGED", "CHANGED", "APPEARED", "DISAPPEARED")
SOURCES = ("map", "drive")
MAX_LINE_BYTES = 16 << 20  # one landmark line; a longer one is refused, not read
MAX_OBSERVATIONS = 100_000  # per landmark
MAX_GROUND_TRUTH_BYTES = 1 << 30  # 100 drives x 1000 frames is about 250 MB


# ----------------------------------------------------------------------------- input
def _box_ok(b: Any) -> bool:
    return (isinstance(b, list) and len(b) == 4 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                        and math.isfinite(v) for v in b) and b[2] > b[0] and b[3] > b[1])


def landmark_problem(r: Any) -> Optional[str]:
    """'field: message' for the first field of a landmark record the scorer cannot use; None if usable."""
    if not isinstance(r, dict):
        return "a landmark record must be a JSON object"
    if not isinstance(r.get("id"), str):
        return "id: must be a string"
    if r.get("status") not in STATUSES:
        return f"status: must be one of {', '.join(STATUSES)}, got {json.dumps(r.get('status'))[:40]}"
    pos = r.get("position")
    if pos is not None and not (isinstance(pos, list) and len(pos) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pos)):
        return "position: must be null or 3 finite numbers"
    obs = r.get("observations")
    if not isinstance(obs, list):
        return "observations: must be a list"
    if len(obs) > MAX_OBSERVATIONS:
        return f"observations: more than {MAX_OBSERVATIONS}"
    for j, o in enumerate(obs):
        if not isinstance(o, dict):
            return f"observations[{j}]: must be an object"
        if o.get("source") not in SOURCES:
            return f"observations[{j}].source: must be map or drive"
        if not isinstance(o.get("stamp_ns"), int) or isinstance(o.get("stamp_ns"), bool):
            return f"observations[{j}].stamp_ns: must be an integer"
        if not _box_ok(o.get("box")):
            return f"observations[{j}].box: must be [x1, y1, x2, y2] with x2 > x1, y2 > y1"
    return None


def read_jsonl(path: str | Path) -> Iterator[dict[str, Any]]:
    """Landmark records of an export .jsonl (ValueError naming FILE:LINE on the first bad one)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such landmark file")
    from ..report.jsonl import json_lines

    for i, r in json_lines(p, MAX_LINE_BYTES):
        problem = landmark_problem(r)
        if problem:
            raise ValueError(f"{p}:{i}: {problem}")
        yield r


def load_landmarks(path: str | Path) -> list[dict[str, Any]]:
    """Landmarks of MAP.db (via the map store's export) or of an export .jsonl file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such map or landmark file")
    with p.open("rb") as fh:
        is_sqlite = fh.read(16) == b"SQLite format 3\x00"
    if not is_sqlite:
        return list(read_jsonl(p))
    try:
        from .export import iter_records
    except ImportError:
        raise ValueError(f"{p}: reading MAP.db needs objcd_ros.mapping.export; pass an export .jsonl") from None
    import sqlite3

    out = []
    try:
        for r in iter_records(str(p)):
            problem = landmark_problem(r)
            if problem:
                raise ValueError(f"{p}: landmark {r.get('id')!r}: {problem}")
            out.append(r)
    except sqlite3.Error as exc:
        raise ValueError(f"{p}: not a readable map store ({exc})") from None
    return out


# ----------------------------------------------------------------------------- ground truth
@dataclass
class Truth:
    """What the scorer needs of a synth-bag ground truth."""

    objects: dict[int, dict[str, Any]]
    boxes: dict[tuple[str, int], list[tuple[int, list[float]]]]  # (source, stamp) -> [(id, box)]
    scope: set[int]
    decidable: set[int]
    keyframe_views: Counter  # id -> keyframes with its box
    drives: list[str]


def _drive_list(gt: dict[str, Any]) -> list[dict[str, Any]]:
    from ..data.ground_truth import drives

    return drives(gt)


def truth_from(gt: dict[str, Any], landmarks: list[dict[str, Any]], drive_names: Optional[list[str]] = None) -> Truth:
    """Index a ground truth (``objects``, keyframes, drives) for the landmarks' scoring."""
    if "objects" not in gt:
        raise ValueError("ground truth has no 'objects' (3D objects): write it with this objcd synth-bag")
    objects = {int(o["id"]): o for o in gt["objects"]}
    all_drives = _drive_list(gt)
    stamps = {o["stamp_ns"] for r in landmarks for o in r["observations"] if o["source"] == "drive"}
    if drive_names:
        unknown = sorted(set(drive_names) - {d["name"] for d in all_drives})
        if unknown:
            raise ValueError(f"ground truth has no drive {unknown[0]!r} (it has {[d['name'] for d in all_drives]})")
        used = [d for d in all_drives if d["name"] in drive_names]
    else:
        used = [d for d in all_drives if stamps & {f["stamp_ns"] for f in d["frames"]}] or all_drives[:1]
    boxes: dict[tuple[str, int], list[tuple[int, list[float]]]] = {}
    seen_key, seen_drive, kf_views = set(), set(), Counter()
    for k in gt["keyframes"]:
        boxes[("map", k["stamp_ns"])] = ([(int(o["id"]), o["box"]) for o in k["objects"]]
                                         + [(int(o["id"]), o["box"]) for o in k.get("ignored", [])])
        kf_views.update(int(o["id"]) for o in k["objects"])
        seen_key.update(k.get("visibility", {}).get("visible", [o["id"] for o in k["objects"]]))
    for d in used:
        for f in d["frames"]:
            live = [(int(o["id"]), o["box_live"]) for o in f["objects"] if o.get("box_live")]
            boxes[("drive", f["stamp_ns"])] = live + [(int(o["id"]), o["box"]) for o in f.get("ignored", [])]
            seen_drive.update(f.get("visibility", {}).get("visible", [i for i, _ in live]))
    scope = {int(i) for i in seen_key | seen_drive} & set(objects)
    decidable = {int(i) for i in seen_key & seen_drive} & set(objects)
    return Truth(objects, boxes, scope, decidable, kf_views, [d["name"] for d in used])


# ----------------------------------------------------------------------------- association
@dataclass
class Assigned:
    """One landmark's association: object id (None: unmatched), votes per object, votes per source."""

    record: dict[str, Any]
    object_id: Optional[int]
    votes: Counter = field(default_factory=Counter)
    sources: Counter = field(default_factory=Counter)  # of the votes for object_id
    without_truth: int = 0  # observations in no ground-truth image

    @property
    def n_votes(self) -> int:
        return self.votes.get(self.object_id, 0) if self.object_id is not None else 0


def _centre(obj: dict[str, Any], epoch: str = "map") -> Optional[np.ndarray]:
    geo = obj.get("geometry") or {}
    other = "drive" if epoch == "map" else "map"
    g = geo.get(epoch) or geo.get(other)
    pos = g["position"] if g else obj.get("position")
    return None if pos is None else np.asarray(pos, float)


def associate(r: dict[str, Any], truth: Truth, min_iou: float = 0.5) -> Assigned:
    """The ground-truth object of one landmark (module docstring: majority of box votes, position tie-break)."""
    from ..report.changes import iou

    votes: Counter = Counter()
    by_source: dict[int, Counter] = defaultdict(Counter)
    missing = 0
    for o in r["observations"]:
        cands = truth.boxes.get((o["source"], o["stamp_ns"]))
        if cands is None:
            missing += 1
            continue
        best = max(((iou(o["box"], b), i) for i, b in cands), default=(0.0, None))
        if best[1] is not None and best[0] >= min_iou:
            votes[best[1]] += 1
            by_source[best[1]][o["source"]] += 1
    if not votes:
        return Assigned(r, None, votes, Counter(), missing)
    top = max(votes.values())
    tied = sorted(i for i, v in votes.items() if v == top)
    if len(tied) > 1 and r.get("position") is not None:
        p = np.asarray(r["position"], float)

        def dist(i: int) -> float:
            c = _centre(truth.objects[i]) if i in truth.objects else None
            return float(np.linalg.norm(p - c)) if c is not None else math.inf

        tied.sort(key=lambda i: (dist(i), i))
    win = tied[0]
    return Assigned(r, win, votes, by_source[win], missing)


# ----------------------------------------------------------------------------- scoring
def _prf(hits: int, n_pred: int, n_true: int, hits_true: int) -> dict[str, Optional[float]]:
    """Precision over the predictions (``hits`` right), recall over the truth (``hits_true`` of it found)."""
    p = hits / n_pred if n_pred else None
    rc = hits_true / n_true if n_true else None
    f1 = 2 * p * rc / (p + rc) if p and rc else (0.0 if p is not None and rc is not None else None)
    return {"precision": p, "recall": rc, "f1": f1}


def _rank(a: Assigned) -> tuple:
    return (-a.n_votes, -len(a.record["observations"]), a.record["id"])


def _errors(per_object: dict[int, list[Assigned]], truth: Truth) -> dict[int, tuple[str, float]]:
    """Object id -> (id of the landmark that places it, position error in m)."""
    out = {}
    for gid, lms in per_object.items():
        placed = sorted((a for a in lms if a.record.get("position") is not None), key=_rank)
        if not placed or gid not in truth.objects:
            continue
        a = placed[0]
        epoch = "map" if a.sources.get("map", 0) >= a.sources.get("drive", 0) else "drive"
        c = _centre(truth.objects[gid], epoch)
        if c is not None:
            out[gid] = (a.record["id"], float(np.linalg.norm(np.asarray(a.record["position"], float) - c)))
    return out


def _stats(v: list[float]) -> dict[str, Any]:
    if not v:
        return {"n": 0, "median": None, "p90": None}
    return {"n": len(v), "median": float(np.median(v)), "p90": float(np.percentile(v, 90))}


def evaluate_map(landmarks: Iterable[dict[str, Any]], gt: dict[str, Any], min_iou: float = 0.5,
                 drive_names: Optional[list[str]] = None, min_keyframes: int = 3) -> dict[str, Any]:
    """Per-object scores of an object map (module docstring); a JSON-able dict."""
    lms = list(landmarks)
    truth = truth_from(gt, lms, drive_names)
    assigned = [associate(r, truth, min_iou) for r in lms]
    per_object: dict[int, list[Assigned]] = defaultdict(list)
    for a in assigned:
        if a.object_id is not None:
            per_object[a.object_id].append(a)
    status_of = {i: truth.objects[i]["status"] for i in truth.objects}
    changed = {i for i in truth.scope if status_of[i] != "UNCHANGED"}
    preds = [a for a in assigned if a.record["status"] in CHANGES]
    found, found_status, predicted, duplicates = set(), set(), {}, Counter()
    for gid, group in per_object.items():
        group.sort(key=_rank)
        claims = [a for a in group if a.record["status"] in CHANGES]
        rep = claims[0] if claims else group[0]
        predicted[gid] = rep.record["status"]
        for a in group:
            if a is not rep:
                duplicates[a.record["status"]] += 1
        if claims and status_of.get(gid, "UNCHANGED") != "UNCHANGED":
            found.add(gid)
            if rep.record["status"] == status_of[gid]:
                found_status.add(gid)
    confusion = {s: Counter() for s in TRUE_STATUSES}
    for gid in sorted(truth.scope):
        confusion[status_of[gid]][predicted.get(gid, "missing")] += 1
    unmatched = Counter(a.record["status"] for a in assigned if a.object_id is None)
    errors = _errors(per_object, truth)
    multi = [e for g, (_, e) in errors.items() if truth.keyframe_views[g] >= min_keyframes]
    err_of = {lid: e for lid, e in errors.values()}
    return {
        "landmarks": len(lms), "tentative": sum(1 for r in lms if r.get("position") is None),
        "matched_landmarks": sum(1 for a in assigned if a.object_id is not None),
        "unmatched_landmarks": sum(unmatched.values()), "unmatched_by_status": dict(unmatched),
        "duplicate_landmarks": sum(duplicates.values()), "duplicates_by_status": dict(duplicates),
        "observations_without_truth": sum(a.without_truth for a in assigned),
        "objects_in_scope": len(truth.scope), "objects_with_landmarks": len(set(per_object) & truth.scope),
        "changed_objects": len(changed), "changed_by_status": dict(Counter(status_of[i] for i in changed)),
        "decidable_changed_objects": len(changed & truth.decidable),
        "confirmed_changes": len(preds), "drives": truth.drives,
        "any_change": {**_prf(len(found), len(preds), len(changed), len(found & changed)), "found": len(found),
                       "decidable_recall": (len(found & truth.decidable) / len(changed & truth.decidable)
                                            if changed & truth.decidable else None)},
        "exact_status": {**_prf(len(found_status), len(preds), len(changed), len(found_status & changed)),
                         "found": len(found_status)},
        "confusion": {s: dict(c) for s, c in confusion.items()},
        "position_error_m": {"all": _stats([e for _, e in errors.values()]),
                             f"keyframes_ge_{min_keyframes}": _stats(multi)},
        "rows": [{"id": a.record["id"], "status": a.record["status"], "object_id": a.object_id,
                  "object_status": status_of.get(a.object_id) if a.object_id is not None else None,
                  "votes": a.n_votes, "position_error_m": err_of.get(a.record["id"])} for a in assigned],
    }


# ----------------------------------------------------------------------------- report
def _pct(v: Optional[float]) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _m(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.2f} m"


def format_scores(ev: dict[str, Any], report_ev: Optional[dict[str, Any]] = None) -> str:
    """The map figures for people (and today's per-record report score beside them)."""
    a, s = ev["any_change"], ev["exact_status"]
    lines = [f"object map vs ground truth (drives: {', '.join(ev['drives'])}): {ev['landmarks']} landmarks "
             f"({ev['tentative']} tentative, {ev['unmatched_landmarks']} on no object, "
             f"{ev['duplicate_landmarks']} duplicates), {ev['objects_in_scope']} objects in scope, "
             f"{ev['objects_with_landmarks']} with a landmark",
             f"changed objects: {ev['changed_objects']} {ev['changed_by_status']} "
             f"({ev['decidable_changed_objects']} decidable); confirmed changes: {ev['confirmed_changes']}",
             f"{'':22}{'precision':>10}{'recall':>10}{'F1':>10}",
             f"{'map, any change':22}{_pct(a['precision']):>10}{_pct(a['recall']):>10}{_pct(a['f1']):>10}"
             f"   (decidable recall {_pct(a['decidable_recall'])})",
             f"{'map, exact status':22}{_pct(s['precision']):>10}{_pct(s['recall']):>10}{_pct(s['f1']):>10}"]
    if report_ev is not None:
        rp, rr = report_ev.get("precision"), report_ev.get("recall")
        f1 = 2 * rp * rr / (rp + rr) if rp and rr else None
        rsp, rsr = report_ev.get("status_precision"), report_ev.get("status_recall")
        sf1 = 2 * rsp * rsr / (rsp + rsr) if rsp and rsr else None
        lines += [f"{'report, any change':22}{_pct(rp):>10}{_pct(rr):>10}{_pct(f1):>10}"
                  f"   ({report_ev['predicted_changes']} confirmed records, {report_ev['true_changes']} changed)",
                  f"{'report, exact status':22}{_pct(rsp):>10}{_pct(rsr):>10}{_pct(sf1):>10}"]
    cols = list(STATUSES) + ["missing"]
    short = {"UNCHANGED": "UNCH", "CHANGED": "CHNG", "APPEARED": "APPR", "DISAPPEARED": "DISA", "UNOBSERVED": "UNOB",
             "missing": "none"}
    lines.append("confusion per object (rows: true status; columns: predicted, none = no landmark)")
    lines.append(f"  {'':<12}" + " ".join(f"{short[c]:>6}" for c in cols))
    for t, row in ev["confusion"].items():
        lines.append(f"  {t:<12}" + " ".join(f"{row.get(c, 0):>6}" for c in cols))
    for name, by in (("on no object", ev["unmatched_by_status"]), ("duplicates", ev["duplicates_by_status"])):
        lines.append(f"  {name:<12}" + " ".join(f"{by.get(c, 0):>6}" for c in STATUSES))
    pe = ev["position_error_m"]
    multi = next(k for k in pe if k != "all")
    lines.append(f"position error: median {_m(pe['all']['median'])}, p90 {_m(pe['all']['p90'])} "
                 f"({pe['all']['n']} objects); objects in >= {multi.rsplit('_', 1)[1]} keyframes: median "
                 f"{_m(pe[multi]['median'])}, p90 {_m(pe[multi]['p90'])} ({pe[multi]['n']})")
    if ev["observations_without_truth"]:
        lines.append(f"note: {ev['observations_without_truth']} observations are in no ground-truth image")
    return "\n".join(lines)


def add_eval_parser(map_subparsers: Any) -> None:
    """Register ``objcd map eval`` under the ``objcd map`` group's subparsers."""
    p = map_subparsers.add_parser(
        "eval", help="score an object map against a synth-bag ground truth, per physical object",
        description="Per physical object: precision, recall and F1 of the confirmed changes (any change and "
                    "exact status; a second landmark on one object is a false change), the confusion per "
                    "status, landmark position error. Rules: docs/map.md, 'Evaluation and ground truth'.")
    p.add_argument("map", metavar="MAP", help="MAP.db, or a landmark export (.jsonl, objcd map export)")
    p.add_argument("--ground-truth", required=True, metavar="GT.json", help="synth-bag ground_truth.json")
    p.add_argument("--report", default=None, metavar="REPORT.jsonl",
                   help="also score this change report (objcd replay) and print it beside the map figures")
    p.add_argument("--drive", action="append", default=None, metavar="NAME",
                   help="score these ground-truth drives (default: those the landmarks observed)")
    p.add_argument("--min-iou", type=float, default=0.5, help="box IoU for an observation to vote (default 0.5)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write every figure as JSON")
    p.set_defaults(func=run_eval)


def load_ground_truth(path: str | Path) -> dict[str, Any]:
    """A synth-bag ground truth (ValueError naming the file when it is not one)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such ground-truth file")
    if p.stat().st_size > MAX_GROUND_TRUTH_BYTES:
        raise ValueError(f"{p}: larger than {MAX_GROUND_TRUTH_BYTES >> 20} MB, not a synth-bag ground truth")
    try:
        gt = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not JSON ({getattr(exc, 'msg', exc)})") from None
    if not isinstance(gt, dict) or "keyframes" not in gt:
        raise ValueError(f"{p}: not a synth-bag ground truth (no 'keyframes')")
    return gt


def score_map(map_path: str | Path, gt: dict[str, Any], report: Optional[str | Path] = None, min_iou: float = 0.5,
              drive_names: Optional[list[str]] = None) -> tuple[dict[str, Any], Optional[dict[str, Any]]]:
    """(map scores, today's per-record report scores or None) of MAP.db / an export against ``gt``;
    the map scores hold the report's under ``report`` (without its rows)."""
    ev = evaluate_map(load_landmarks(map_path), gt, min_iou, drive_names)
    rev = None
    if report:
        from ..report.changes import evaluate, read_report

        rev = evaluate(read_report(report)[1], gt)
        ev["report"] = {k: v for k, v in rev.items() if k != "rows"}
    return ev, rev


def run_eval(args: Any) -> int:
    """``objcd map eval``: print (and optionally write) the map's scores."""
    if not 0.0 < args.min_iou <= 1.0:
        raise ValueError(f"--min-iou must be in (0, 1], got {args.min_iou}")
    ev, rev = score_map(args.map, load_ground_truth(args.ground_truth), args.report, args.min_iou, args.drive)
    print(format_scores(ev, rev))
    if args.json:
        Path(args.json).write_text(json.dumps(ev, indent=1) + "\n")
    return 0
