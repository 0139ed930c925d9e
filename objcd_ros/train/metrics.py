"""Evaluation metrics: box IoU and assignment, AP50 per class, change-mask mIoU, change P/R/F1."""
from __future__ import annotations

from collections import defaultdict
from typing import Dict, List, Sequence, Tuple

import numpy as np


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) IoU of xyxy boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None] - inter, 1e-12)


def assign_detections(det_boxes: np.ndarray, det_scores: np.ndarray, gt_boxes: np.ndarray,
                      thr: float = 0.5, det_labels=None, gt_labels=None) -> np.ndarray:
    """(n_det,) ground-truth index of each detection (-1: none), greedy by score, IoU >= thr,
    each ground-truth object at most once; with labels only same-class pairs."""
    iou = box_iou(det_boxes, gt_boxes)
    if det_labels is not None and gt_labels is not None and iou.size:
        iou = np.where(np.asarray(det_labels)[:, None] == np.asarray(gt_labels)[None], iou, 0.0)
    out = np.full(len(det_boxes), -1, np.int64)
    used = np.zeros(len(gt_boxes), bool)
    for d in np.argsort(-np.asarray(det_scores), kind="stable"):
        if iou.shape[1] == 0:
            break
        cand = np.where(used, -1.0, iou[d])
        g = int(np.argmax(cand))
        if cand[g] >= thr:
            out[d] = g
            used[g] = True
    return out


def average_precision(scores: Sequence[float], tp: Sequence[bool], n_gt: int) -> float:
    """All-point interpolated AP (VOC 2010+); NaN without ground truth."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    t = np.asarray(tp, bool)[order]
    ctp, cfp = np.cumsum(t), np.cumsum(~t)
    rec = ctp / n_gt
    prec = ctp / np.maximum(ctp + cfp, 1)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


class APMeter:
    """AP50 per class and class-agnostic over many images."""

    def __init__(self, classes: Sequence[str]) -> None:
        self.classes = list(classes)
        self.dets: Dict[int, List[Tuple[float, bool]]] = defaultdict(list)
        self.n_gt: Dict[int, int] = defaultdict(int)
        self.agn: List[Tuple[float, bool]] = []
        self.agn_gt = 0

    def update(self, boxes, labels, scores, gt_boxes, gt_labels, ignore=None) -> None:
        """One image; ``ignore`` (K, 4): regions of objects too small to annotate (benchmark v2):
        a detection there that matches no annotated object is neither right nor wrong."""
        gt_labels = np.asarray(gt_labels, np.int64)
        labels = np.asarray(labels, np.int64)
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        scores = np.asarray(scores, np.float64).reshape(-1)
        if ignore is not None and len(ignore) and len(boxes):
            free = assign_detections(boxes, scores, gt_boxes, 0.5) < 0
            drop = free & (box_iou(boxes, ignore).max(1) >= 0.5)
            boxes, labels, scores = boxes[~drop], labels[~drop], scores[~drop]
        for c in np.unique(gt_labels):
            self.n_gt[int(c)] += int((gt_labels == c).sum())
        self.agn_gt += len(gt_labels)
        a = assign_detections(boxes, scores, gt_boxes, 0.5, labels, gt_labels)
        for s, l, g in zip(scores, labels, a):
            self.dets[int(l)].append((float(s), g >= 0))
        b = assign_detections(boxes, scores, gt_boxes, 0.5)
        self.agn.extend((float(s), g >= 0) for s, g in zip(scores, b))

    def per_class(self) -> Dict[str, float]:
        out = {}
        for c, name in enumerate(self.classes):
            d = self.dets.get(c, [])
            out[name] = average_precision([x[0] for x in d], [x[1] for x in d], self.n_gt.get(c, 0))
        return out

    def mean(self) -> float:
        vals = [v for v in self.per_class().values() if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")

    def agnostic(self) -> float:
        return average_precision([x[0] for x in self.agn], [x[1] for x in self.agn], self.agn_gt)


class MaskIoUMeter:
    """mIoU of binary change masks: the mean of the IoU of 'changed' and of 'not changed'."""

    def __init__(self) -> None:
        self.tp = self.fp = self.fn = self.tn = 0

    def update(self, pred: np.ndarray, gt: np.ndarray) -> None:
        p, g = np.asarray(pred) > 0, np.asarray(gt) > 0
        if p.shape != g.shape:
            raise ValueError(f"mask shapes differ: {p.shape} vs {g.shape}")
        self.tp += int((p & g).sum())
        self.fp += int((p & ~g).sum())
        self.fn += int((~p & g).sum())
        self.tn += int((~p & ~g).sum())

    @property
    def value(self) -> float:
        total = self.tp + self.fp + self.fn + self.tn
        if total == 0:
            return float("nan")
        ch = self.tp / max(self.tp + self.fp + self.fn, 1)
        bg = self.tn / max(self.tn + self.fp + self.fn, 1)
        return 0.5 * (ch + bg)


class ChangeMeter:
    """Object-level change precision / recall / F1; out-of-view objects are counted apart."""

    def __init__(self) -> None:
        self.tp = self.fp = self.fn = 0
        self.oov_flagged = self.oov_seen = 0

    def update(self, pred_changed: np.ndarray, det_to_gt: np.ndarray, gt_changed: np.ndarray,
               gt_oov: np.ndarray) -> None:
        """pred_changed (n_det,) bool; det_to_gt (n_det,) gt index or -1; gt_changed, gt_oov (n_gt,) bool."""
        hit = np.zeros(len(gt_changed), bool)
        for flag, g in zip(np.asarray(pred_changed, bool), det_to_gt):
            if g >= 0 and gt_oov[g]:
                self.oov_seen += 1
                self.oov_flagged += int(flag)
                continue
            if not flag:
                continue
            if g >= 0 and gt_changed[g] and not hit[g]:
                hit[g] = True
                self.tp += 1
            else:
                self.fp += 1
        self.fn += int((np.asarray(gt_changed, bool) & ~hit).sum())

    def merge(self, other: "ChangeMeter") -> "ChangeMeter":
        """Add another meter's counts (e.g. per-pair meters pooled over a fold); returns self."""
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn
        self.oov_flagged += other.oov_flagged
        self.oov_seen += other.oov_seen
        return self

    def prf(self) -> Tuple[float, float, float]:
        p = self.tp / (self.tp + self.fp) if self.tp + self.fp else float("nan")
        r = self.tp / (self.tp + self.fn) if self.tp + self.fn else float("nan")
        f = 2 * p * r / (p + r) if (p + r) > 0 else (0.0 if self.tp + self.fp + self.fn else float("nan"))
        return p, r, f


def roc_auc(scores: Sequence[float], positive: Sequence[bool]) -> float:
    """Area under the ROC curve (ties count half); NaN without both classes."""
    from scipy.stats import rankdata

    s = np.asarray(scores, np.float64).reshape(-1)
    y = np.asarray(positive, bool).reshape(-1)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def recall_at_precision(scores: Sequence[float], positive: Sequence[bool], precision: float) -> Tuple[float, float]:
    """(best recall with precision >= ``precision``, the score threshold giving it; NaN, NaN when none)."""
    s = np.asarray(scores, np.float64).reshape(-1)
    y = np.asarray(positive, bool).reshape(-1)
    if not y.any():
        return float("nan"), float("nan")
    order = np.argsort(-s, kind="stable")
    tp = np.cumsum(y[order])
    k = np.arange(1, len(s) + 1)
    last = np.r_[s[order][1:] != s[order][:-1], True]  # only cut between distinct scores
    ok = (tp / k >= precision) & last
    if not ok.any():
        return 0.0, float("nan")
    best = int(np.argmax(np.where(ok, tp, -1)))
    return float(tp[best] / y.sum()), float(s[order][best])
