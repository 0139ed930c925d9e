"""``objcd eval``: per viewpoint set and method, the paper's figures and ours.

Per pair, on ground-truth boxes: the paper's matching accuracy and the change-mask
IoU (the paper's bracketed figures). On detected boxes: detector AP50 (all
detections down to score 0.01), matching accuracy with detections assigned to
ground truth by IoU >= 0.5 (a false detection or an undetected object is a wrong
pair), change-mask mIoU, object-level change precision / recall / F1 (objects
that are unmatched only because they are out of the other view are counted
apart), and the latency of ``infer`` on detections.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from ..data.metrics import matching_counts
from .metrics import APMeter, ChangeMeter, MaskIoUMeter, assign_detections, recall_at_precision, roc_auc

AP_SCORE_THRESHOLD = 0.01
LATENCY_PAIRS = 8  # per set: the first pairs are timed (a third pass costs CPU)
# benchmark v2 reasons for an unmatched object that did not change (it is just not seen in the other view)
OOV_WORDS = ("out_of_view", "out-of-view", "outside", "fov", "not_visible", "occluded", "too_small")


def _unmatched_kinds(rec: dict, v: int, unmatched: np.ndarray) -> tuple:
    """(changed, out_of_view) per object of view v from the raw record.

    An unmatched object is out of view when its record says so (an unmatched reason
    naming the view) or, in benchmark v1, when its change kind is 'unchanged'.
    Without either annotation every unmatched object counts as changed.
    """
    objs = rec["views"][v].get("objects", [])
    changed = np.array([bool(o.get("changed", False)) for o in objs], bool)
    oov = np.zeros(len(objs), bool)
    for k, o in enumerate(objs):
        if not unmatched[k]:
            continue
        reason = str(o.get("unmatched_reason", o.get("reason", o.get("unmatched", ""))) or "").lower()
        kind = o.get("change")
        if any(w in reason for w in OOV_WORDS) or (not reason and kind == "unchanged"):
            oov[k] = True
        else:
            changed[k] = True
    return changed, oov & ~changed


def gt_change_kinds(s, rec: dict) -> tuple:
    """((changed, out_of_view) of view 0, (changed, out_of_view) of view 1): per ground-truth
    object of a pair (sample ``s``, raw record ``rec``), what the change scoring compares with."""
    n, m = len(s.boxes0), len(s.boxes1)
    un0, un1 = s.unmatched()
    um0, um1 = np.zeros(n, bool), np.zeros(m, bool)
    um0[un0], um1[un1] = True, True
    return _unmatched_kinds(rec, 0, um0), _unmatched_kinds(rec, 1, um1)


def detection_assignment(rd, s) -> tuple:
    """(keyframe, live) detection -> ground-truth index (-1: none) of an ``infer`` result."""
    return (assign_detections(rd.keyframe.boxes, rd.keyframe.scores, s.boxes0),
            assign_detections(rd.live.boxes, rd.live.scores, s.boxes1))


def change_flags(rd) -> tuple:
    """(keyframe, live) per detection: reported as a change (changed, appeared or disappeared)."""
    from ..model.status import ChangeStatus

    changed_st = {ChangeStatus.CHANGED, ChangeStatus.APPEARED, ChangeStatus.DISAPPEARED}
    pc0 = np.zeros(len(rd.keyframe), bool)
    pc1 = np.zeros(len(rd.live), bool)
    for ch in rd.changes:
        if ch.status in changed_st:
            if ch.keyframe_index >= 0:
                pc0[ch.keyframe_index] = True
            if ch.live_index >= 0:
                pc1[ch.live_index] = True
    return pc0, pc1


def score_changes(meter: ChangeMeter, rd, assignment: tuple, kinds: tuple) -> None:
    """Add one pair's object-level change decisions (``infer`` result ``rd``) to ``meter``;
    ``assignment`` from ``detection_assignment``, ``kinds`` from ``gt_change_kinds``."""
    pc0, pc1 = change_flags(rd)
    meter.update(pc0, assignment[0], *kinds[0])
    meter.update(pc1, assignment[1], *kinds[1])


def low_threshold(model, threshold: float) -> Any:
    """The model's own inference settings with the detector score threshold ``threshold``
    (pass as ``settings=``: the model itself is not changed)."""
    return dataclasses.replace(model.settings(), score_threshold=threshold)


def _F(s) -> Optional[np.ndarray]:
    from ..geometry import fundamental_from_poses

    if s.F is not None:
        return np.asarray(s.F, np.float64)
    return None if s.T_0to1 is None else fundamental_from_poses(s.K0, s.K1, s.T_0to1)


def _H(s, cfg) -> Optional[np.ndarray]:
    """The rotation homography when the pose is known and the baseline small (position prior)."""
    from ..geometry.homography import rotation_homography

    if cfg.position_prior != "homography" or s.T_0to1 is None:
        return None
    return rotation_homography(s.K0, s.K1, s.T_0to1, cfg.homography_max_baseline)


def detected_matching_counts(pred: np.ndarray, a0: np.ndarray, a1: np.ndarray, gt: np.ndarray,
                             n: int, m: int) -> tuple:
    """(correct, total) pairs with detections mapped to ground truth (a0, a1: det -> gt or -1).

    Predicted pairs (matched and phi) are compared after mapping; a pair with an
    unmapped (false) detection is wrong; a ground-truth pair of which no object was
    detected adds one wrong pair.
    """
    gt_set = {(int(i), int(j)) for i, j in np.asarray(gt).reshape(-1, 2)}
    gm0 = {i for i, _ in gt_set}
    gm1 = {j for _, j in gt_set}
    gt_set |= {(i, -1) for i in range(n) if i not in gm0} | {(-1, j) for j in range(m) if j not in gm1}
    pred = np.asarray(pred, np.int64).reshape(-1, 2)
    pairs = [(int(i), int(j)) for i, j in pred]
    p0, p1 = set(pred[:, 0].tolist()), set(pred[:, 1].tolist())
    pairs += [(i, -1) for i in range(len(a0)) if i not in p0] + [(-1, j) for j in range(len(a1)) if j not in p1]
    correct = 0
    for i, j in pairs:
        gi = -1 if i < 0 else int(a0[i])
        gj = -1 if j < 0 else int(a1[j])
        if (i >= 0 and gi < 0) or (j >= 0 and gj < 0):
            continue  # false detection
        correct += int((gi, gj) in gt_set)
    found0, found1 = set(a0[a0 >= 0].tolist()), set(a1[a1 >= 0].tolist())
    missed = sum(1 for i, j in gt_set if (i < 0 or i not in found0) and (j < 0 or j not in found1))
    return correct, len(pairs) + missed


def matched_change_scores(r, s, threshold: float) -> List[tuple]:
    """(change score, changed, same category, reported CHANGED) of every CORRECTLY matched pair of an
    ``infer`` result on ground-truth boxes: the change network's own task, apart from the matching."""
    gt = {(int(i), int(j)) for i, j in np.asarray(s.matches).reshape(-1, 2)}
    score = r.distances if r.change_scores is None else r.change_scores
    out = []
    for k, (i, j) in enumerate(np.asarray(r.matches).reshape(-1, 2)):
        if (int(i), int(j)) in gt:
            out.append((float(score[k]), bool(s.changed0[i] or s.changed1[j]), bool(s.labels0[i] == s.labels1[j]),
                        bool(score[k] > threshold)))
    return out


def change_net_figures(rows: Sequence[tuple]) -> Dict[str, float]:
    """ROC AUC (changed vs unchanged, all and same-category replacements), CHANGED precision / recall
    at the model's threshold and the best recall at precision >= 0.8, on correctly matched gt pairs."""
    nan = float("nan")
    if not rows:
        return {"cn_pairs": 0, "cn_changed": 0, "cn_auc": nan, "cn_auc_same": nan, "cn_p": nan, "cn_r": nan,
                "cn_r_at_p80": nan, "cn_r_same": nan}
    a = np.asarray(rows, np.float64)
    score, y, same, flag = a[:, 0], a[:, 1] > 0.5, a[:, 2] > 0.5, a[:, 3] > 0.5
    tp = int((flag & y).sum())
    return {"cn_pairs": int(len(a)), "cn_changed": int(y.sum()), "cn_auc": roc_auc(score, y),
            "cn_auc_same": roc_auc(score[same], y[same]),
            "cn_p": tp / flag.sum() if flag.any() else nan, "cn_r": tp / y.sum() if y.any() else nan,
            "cn_r_at_p80": recall_at_precision(score, y, 0.8)[0],
            "cn_r_same": (flag & y & same).sum() / (y & same).sum() if (y & same).any() else nan}


def _masks_update(meter: MaskIoUMeter, r, s) -> None:
    if s.change_mask0 is not None:
        meter.update(r.keyframe_mask, s.change_mask0)
    if s.change_mask1 is not None:
        meter.update(r.live_mask, s.change_mask1)


def evaluate_method(model, ds, indices: Sequence[int], progress: bool = True, label: str = "",
                    gt_only: bool = False, export: Any = None) -> List[Dict[str, Any]]:
    """Rows (one per viewpoint set, plus 'all') of every figure for one model
    (``gt_only``: only the ground-truth-box figures; the detection ones are NaN).
    ``export``: a ``data.socd.SocdResultsWriter`` that gets every pair's changed objects."""
    from tqdm import tqdm

    from .coco_metrics import ChangeCocoMeter, changed_objects, gt_changed

    cfg = model.cfg
    per: Dict[Any, Dict[str, Any]] = defaultdict(lambda: {
        "acc_gt": [0, 0], "acc_det": [0, 0], "ap": APMeter(cfg.classes), "miou_gt": MaskIoUMeter(),
        "miou_det": MaskIoUMeter(), "change": ChangeMeter(), "lat": [], "pairs": 0, "gate_pos": [], "gate_neg": [],
        "coco": ChangeCocoMeter(ds.categories), "pair_change": []})
    for idx in tqdm(indices, desc=label or cfg.method, unit="pair", disable=not progress, file=sys.stderr):
        s = ds[idx]
        rec = ds.records[idx]
        F, H = _F(s), _H(s, cfg)
        n, m = len(s.boxes0), len(s.boxes1)
        for key in (s.set_id, "all"):
            per[key]["pairs"] += 1
        # ground-truth boxes; detections (all down to AP_SCORE_THRESHOLD for AP, the configured threshold
        # for the rest): one backbone pass per image for the three views
        if gt_only:
            kv = model.encode(s.image0, boxes=s.boxes0, labels=s.labels0)
            lv = model.encode(s.image1, boxes=s.boxes1, labels=s.labels1)
        else:
            low = low_threshold(model, min(AP_SCORE_THRESHOLD, cfg.score_threshold))
            k_all, kv, kd = model.encode_several(s.image0, [(s.boxes0, s.labels0, None), cfg.score_threshold], low)
            l_all, lv, ld = model.encode_several(s.image1, [(s.boxes1, s.labels1, None), cfg.score_threshold], low)
        r = model.infer(lv, kv, F, H)
        c, t = matching_counts(r.matches, s.matches, n, m)
        P = r.extras.get("P")
        gt_mask = np.zeros((n, m), bool)
        if len(s.matches):
            gt_mask[s.matches[:, 0], s.matches[:, 1]] = True
        for key in (s.set_id, "all"):
            per[key]["acc_gt"][0] += c
            per[key]["acc_gt"][1] += t
            _masks_update(per[key]["miou_gt"], r, s)
            per[key]["pair_change"].extend(matched_change_scores(r, s, cfg.change_threshold))
            if P is not None and P.size:
                per[key]["gate_pos"].extend(P[gt_mask].tolist())
                per[key]["gate_neg"].extend(P[~gt_mask].tolist())
        if gt_only:
            continue
        rd = model.infer(ld, kd, F, H)
        assignment = detection_assignment(rd, s)
        cd, td = detected_matching_counts(rd.matches, *assignment, s.matches, n, m)
        kinds = gt_change_kinds(s, rec)
        dets = [changed_objects(rd, v) for v in (0, 1)]
        gts = [gt_changed(s, v) for v in (0, 1)]
        if export is not None:
            export.add(rec, [(s.image0.shape[1], s.image0.shape[0]), (s.image1.shape[1], s.image1.shape[0])], dets, gts)
        for key in (s.set_id, "all"):
            d = per[key]
            d["acc_det"][0] += cd
            d["acc_det"][1] += td
            d["ap"].update(k_all.boxes.numpy(), k_all.labels.numpy(), k_all.scores.numpy(), s.boxes0, s.labels0,
                           getattr(s, "ignore0", None))
            d["ap"].update(l_all.boxes.numpy(), l_all.labels.numpy(), l_all.scores.numpy(), s.boxes1, s.labels1,
                           getattr(s, "ignore1", None))
            _masks_update(d["miou_det"], rd, s)
            score_changes(d["change"], rd, assignment, kinds)
            for v in (0, 1):
                d["coco"].update(*dets[v], *gts[v])
        if len(per[s.set_id]["lat"]) < LATENCY_PAIRS:
            t0 = time.perf_counter()
            model.infer(s.image1, s.image0, F, H)
            dt = (time.perf_counter() - t0) * 1000.0
            per[s.set_id]["lat"].append(dt)
            per["all"]["lat"].append(dt)
    rows = []
    for key in sorted((k for k in per if k != "all"), key=lambda k: (k is None, k)) + ["all"]:
        d = per[key]
        p, rcl, f1 = d["change"].prf()
        coco = d["coco"].table() if not gt_only else None
        cp, cr, cf = coco["all"]["mean"] if coco else (float("nan"),) * 3
        rows.append({
            "method": label or cfg.method, "set": key, "pairs": d["pairs"],
            "acc_gt": d["acc_gt"][0] / d["acc_gt"][1] if d["acc_gt"][1] else float("nan"),
            "acc_det": d["acc_det"][0] / d["acc_det"][1] if d["acc_det"][1] else float("nan"),
            "ap50": d["ap"].agnostic(), "map50": d["ap"].mean(), "ap50_per_class": d["ap"].per_class(),
            "miou_det": d["miou_det"].value, "miou_gt": d["miou_gt"].value,
            "change_p": p, "change_r": rcl, "change_f1": f1,
            "oov_flagged": d["change"].oov_flagged, "oov_seen": d["change"].oov_seen,
            "gate_p_true": float(np.mean(d["gate_pos"])) if d["gate_pos"] else float("nan"),
            "gate_p_wrong": float(np.mean(d["gate_neg"])) if d["gate_neg"] else float("nan"),
            "latency_ms": float(np.median(d["lat"])) if d["lat"] else float("nan"),
            "coco_p50": cp, "coco_r50": cr, "coco_f1_50": cf, "coco": coco,
            **change_net_figures(d["pair_change"]),
        })
    return rows


def load_for_method(weights: Path, method: str, overrides: Optional[Dict[str, Any]] = None):
    """The weights' model with its matching method set to ``method`` (other settings as trained
    unless ``overrides`` changes them; architecture keys cannot change)."""
    import dataclasses

    from ..model.config import ModelConfig
    from ..model.weights import config_path_for, load

    cfg = ModelConfig.from_file(config_path_for(weights))
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides or {}) - names)
    if unknown:
        raise ValueError(f"unknown model config keys in --override: {unknown}")
    return load(weights, dataclasses.replace(cfg, method=method, **(overrides or {})))


def select_pairs(ds, limit: Optional[int] = None, sets: Optional[Sequence[int]] = None) -> List[int]:
    """The pairs ``objcd eval --limit N --sets ...`` evaluates: the first ``N // number of sets``
    of each viewpoint set (all pairs of the chosen sets without a limit)."""
    idx = ds.select(sets)
    if limit is not None:
        per_set: Dict[Any, List[int]] = defaultdict(list)
        for i in idx:
            per_set[ds.records[i].get("set")].append(i)
        k = max(1, limit // max(len(per_set), 1))
        idx = sorted(i for v in per_set.values() for i in v[:k])
    return idx


def evaluate(data: Path, weights: Sequence[Path], methods: Sequence[str], limit: Optional[int] = None,
             sets: Optional[Sequence[int]] = None, progress: bool = True,
             overrides: Optional[Dict[str, Any]] = None, gt_only: bool = False,
             export_socd: Optional[Path] = None) -> List[Dict[str, Any]]:
    """Rows for every method (weights: one file for all methods, or one per method);
    ``export_socd``: write the first method's changed objects there (``SocdResultsWriter``)."""
    from ..data.dataset import load_dataset

    if len(weights) not in (1, len(methods)):
        raise ValueError(f"give one weights file or one per method ({len(methods)}), got {len(weights)}")
    ds = load_dataset(data, load_depth=False)
    idx = select_pairs(ds, limit, sets)
    if not idx:
        raise ValueError(f"no pairs to evaluate in {data} (sets {sets})")
    rows = []
    for k, method in enumerate(methods):
        w = Path(weights[0] if len(weights) == 1 else weights[k])
        model = load_for_method(w, method, overrides)
        export = None
        if export_socd is not None and k == 0:
            from ..data.socd import SocdResultsWriter

            export = SocdResultsWriter(ds.categories)
        with torch.no_grad():
            rows += evaluate_method(model, ds, idx, progress, method, gt_only, export)
        if export is not None:
            for path in export.write(export_socd):
                print(f"wrote {path}", file=sys.stderr)
            if export.dropped:
                print("export: predicted classes without a category id in the dataset (not written): "
                      + ", ".join(f"{n} {c}" for n, c in sorted(export.dropped.items())), file=sys.stderr)
    return rows
