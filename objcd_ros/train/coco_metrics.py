"""COCO-style object-change metrics, as the journal version of the paper reports them.

Every view of every pair is one image; its ground truth is the changed objects of that
view, its detections the objects the model reports as changed (CHANGED, APPEARED or
DISAPPEARED), with their detection scores. Per class and per box-area range (all,
small < 32^2, medium 32^2..96^2, large > 96^2, in pixels), with the rules of the
authors' evaluator (a COCOeval whose accumulate keeps the final precision and recall,
not AP): per image and class, detections in descending score (at most 100) are
greedily matched to the unmatched ground truth of the highest IoU >= 0.5; ground truth
outside the area range is ignored (and a detection matched to it too), as is an
unmatched detection outside the range; precision = TP / (TP + FP), recall = TP /
(ground truth in range); a class without ground truth in a range is NaN there; the
mean is over the classes that are not NaN, and F1 = 2PR / (P + R) (0 when P = R = 0).
Box areas are w * h of the xyxy boxes.
"""
from __future__ import annotations

import math
from collections import defaultdict
from typing import Dict, List, Sequence, Tuple

import numpy as np

from .metrics import box_iou

IOU = 0.5
MAX_DETS = 100
AREA_RANGES: Dict[str, Tuple[float, float]] = {"all": (0.0, 1e10), "small": (0.0, 32.0 ** 2),
                                               "medium": (32.0 ** 2, 96.0 ** 2), "large": (96.0 ** 2, 1e10)}


def _areas(boxes: np.ndarray) -> np.ndarray:
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)


def eval_image(det_boxes: np.ndarray, det_scores: np.ndarray, gt_boxes: np.ndarray,
               area_range: Tuple[float, float]) -> Tuple[int, int, int]:
    """(true positives, false positives, ground truth in range) of one image and class."""
    lo, hi = area_range
    det_boxes = np.asarray(det_boxes, np.float64).reshape(-1, 4)
    gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 4)
    g_ignore = (_areas(gt_boxes) < lo) | (_areas(gt_boxes) > hi)
    g_order = np.argsort(g_ignore, kind="stable")  # ground truth in range first
    d_order = np.argsort(-np.asarray(det_scores, np.float64), kind="stable")[:MAX_DETS]
    iou = box_iou(det_boxes, gt_boxes)
    taken = np.zeros(len(gt_boxes), bool)
    d_area = _areas(det_boxes)
    tp = fp = 0
    for d in d_order:
        best, m = min(IOU, 1 - 1e-10), -1
        for g in g_order:
            if taken[g]:
                continue
            if m > -1 and not g_ignore[m] and g_ignore[g]:
                break  # matched in range already: ignored ground truth cannot do better
            if iou[d, g] < best:
                continue
            best, m = iou[d, g], g
        if m >= 0:
            taken[m] = True
            tp += int(not g_ignore[m])
        elif lo <= d_area[d] <= hi:
            fp += 1
    return tp, fp, int((~g_ignore).sum())


def f1(p: float, r: float) -> float:
    if math.isnan(p) or math.isnan(r):
        return float("nan")
    return 2 * p * r / (p + r) if p + r > 0 else 0.0


class ChangeCocoMeter:
    """Accumulates changed-object detections against changed ground truth, per class and area range."""

    def __init__(self, classes: Sequence[str]) -> None:
        self.classes = list(classes)
        # (area, class) -> [true positives, false positives, ground truth in range]
        self.counts: Dict[Tuple[str, str], List[int]] = defaultdict(lambda: [0, 0, 0])
        self.images = 0
        self.dropped_detections = 0  # predicted classes the ground truth's category list lacks

    def update(self, det_boxes, det_names: Sequence[str], det_scores, gt_boxes, gt_names: Sequence[str]) -> None:
        """One image: predicted changed objects (xyxy, class names, scores) and changed ground truth."""
        self.images += 1
        det_boxes = np.asarray(det_boxes, np.float64).reshape(-1, 4)
        gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 4)
        det_scores = np.asarray(det_scores, np.float64).reshape(-1)
        dn, gn = np.asarray(list(det_names), object), np.asarray(list(gt_names), object)
        self.dropped_detections += int(sum(1 for n in det_names if n not in self.classes))
        for c in self.classes:
            ds, gs = dn == c, gn == c
            if not ds.any() and not gs.any():
                continue
            for area, rng in AREA_RANGES.items():
                tp, fp, n = eval_image(det_boxes[ds], det_scores[ds], gt_boxes[gs], rng)
                cnt = self.counts[(area, c)]
                cnt[0] += tp
                cnt[1] += fp
                cnt[2] += n

    def prf(self, area: str, cls: str) -> Tuple[float, float, float]:
        tp, fp, n = self.counts.get((area, cls), [0, 0, 0])
        if n == 0:
            return float("nan"), float("nan"), float("nan")
        p = tp / (tp + fp) if tp + fp else 0.0
        r = tp / n
        return p, r, f1(p, r)

    def mean(self, area: str) -> Tuple[float, float, float]:
        """Mean precision and recall over the classes that have ground truth in the range; F1 of those."""
        vals = [self.prf(area, c) for c in self.classes]
        ps = [v[0] for v in vals if not math.isnan(v[0])]
        rs = [v[1] for v in vals if not math.isnan(v[1])]
        p = float(np.mean(ps)) if ps else float("nan")
        r = float(np.mean(rs)) if rs else float("nan")
        return p, r, f1(p, r)

    def table(self) -> Dict[str, Dict[str, Tuple[float, float, float]]]:
        """area -> {class: (P, R, F1), ..., "mean": (P, R, F1)}."""
        return {area: {**{c: self.prf(area, c) for c in self.classes}, "mean": self.mean(area)}
                for area in AREA_RANGES}


def changed_objects(rd, view: int) -> Tuple[np.ndarray, List[str], np.ndarray]:
    """(xyxy boxes, class names, detection scores) of the detections of one view (0 keyframe,
    1 live) that an ``infer`` result reports as changed."""
    from .evaluate import change_flags

    flags = change_flags(rd)[view]
    d = rd.keyframe if view == 0 else rd.live
    boxes = np.asarray(d.boxes, np.float64).reshape(-1, 4)
    labels = np.asarray(d.labels, np.int64).reshape(-1)
    scores = np.asarray(d.scores, np.float64).reshape(-1)
    names = [str(d.class_names[int(lab)]) if int(lab) < len(d.class_names) else str(int(lab)) for lab in labels]
    keep = np.flatnonzero(flags)
    return boxes[keep], [names[i] for i in keep], scores[keep]


def gt_changed(s, view: int) -> Tuple[np.ndarray, List[str]]:
    """(xyxy boxes, class names) of a sample's changed ground-truth objects in one view."""
    boxes, labels, ch = (getattr(s, f"{k}{view}") for k in ("boxes", "labels", "changed"))
    sel = np.flatnonzero(np.asarray(ch, bool))
    return np.asarray(boxes, np.float64)[sel].reshape(-1, 4), [s.categories[int(labels[i])] for i in sel]


def markdown_section(rows: Sequence[dict]) -> List[str]:
    """results.md lines: the COCO-style table of every method's 'all' row (empty without one)."""
    alls = [r for r in rows if r["set"] == "all" and r.get("coco")]
    if not alls:
        return []
    out = ["", "Changed objects, COCO style (IoU 0.5; the journal version's metric, rules of the authors' "
               "evaluator): precision / recall / F1 per class and box size (small < 32^2 px, medium < 96^2, "
               "large), all sets; `-` = no changed object of that class and size.", ""]
    for r in alls:
        tab = r["coco"]
        classes = [c for c in tab["all"] if c != "mean"] + ["mean"]
        out += [f"{r['method']}:", "", "| size | " + " | ".join(classes) + " |", "|---|" + "---|" * len(classes)]
        for area in AREA_RANGES:
            cells = []
            for c in classes:
                p, rc, f = tab[area][c]
                cells.append("-" if math.isnan(p) else f"{p:.2f} / {rc:.2f} / {f:.2f}")
            out.append(f"| {area} | " + " | ".join(cells) + " |")
        out.append("")
    return out
