"""``objcd tune``: choose the inference thresholds on a validation split by k-fold cross-validation.

Per pair the detector runs once, at a low score threshold (like ``objcd eval``'s AP pass, with the
class-agnostic NMS off). Every candidate setting then keeps the detections at or above its score
threshold, suppresses cross-class duplicates with the detector's own ``suppress_across_classes``,
encodes the kept boxes on the same backbone features, runs ``infer`` with its match threshold
(gamma; ``sinkhorn_threshold`` for the dustbin models) and applies its change threshold to the
change distances ``infer`` returned (the same float32 comparison ``infer`` makes). Changes are
scored by ``objcd eval``'s functions (``evaluate.score_changes``, ``ChangeMeter``), so a setting's
figures here equal those of ``objcd eval --override ...`` of it on the same pairs.

The pairs are split into k folds of whole scenes (a scene's pairs share the keyframe image), so
every viewpoint set is spread over all folds. A setting's fold F1 is its F1 on one fold; the
chosen setting is the one of the grid with the best mean fold F1 (ties: the better weakest fold,
then the better pooled F1). The report also checks the rule out of sample: choose on k-1 folds,
score the held-out one, pool the held-out counts.
"""
from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .evaluate import (AP_SCORE_THRESHOLD, _F, _H, detection_assignment,
                       gt_change_kinds, load_for_method, score_changes, select_pairs)
from ..model.objcdnet import image_to_tensor
from .metrics import ChangeMeter

#: the grid axes (model config keys; the match threshold is ``gamma`` or ``sinkhorn_threshold``)
AXES = ("score_threshold", "class_agnostic_nms", "gamma", "change_threshold")
DEFAULT_GRID: Dict[str, Tuple[float, ...]] = {
    "score_threshold": (0.3, 0.4, 0.5, 0.6, 0.7),
    "class_agnostic_nms": (0.0, 0.3, 0.5),
    "gamma": (0.5, 0.7, 0.9),
    "change_threshold": (0.05, 0.2, 0.5),
}
#: change thresholds when the model's change score is its calibrated probability (change_score: probability)
PROBABILITY_CHANGE_GRID = (0.3, 0.5, 0.7, 0.9)
#: (lowest, highest) allowed value per axis; the change distance of unit-length features is in [0, 4]
BOUNDS = {"score_threshold": (0.0, 1.0), "class_agnostic_nms": (0.0, 1.0), "gamma": (0.0, 1.0),
          "change_threshold": (0.0, 4.0)}
RULE = ("the grid setting with the best mean F1 over the {k} folds (ties: the better weakest fold, "
        "then the better pooled F1)")
TOP_ROWS = 15  # settings listed in results.md (results.csv has them all)

Setting = Tuple[float, float, float, float]


def _folds_text(k: int) -> str:
    return f"{k} fold" + ("" if k == 1 else "s")


def parse_values(text: str, flag: str, axis: str) -> Tuple[float, ...]:
    """'0.3,0.5' -> (0.3, 0.5) (sorted, distinct); a clear ValueError naming ``flag`` otherwise."""
    lo, hi = BOUNDS[axis]
    vals = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            v = float(part)
        except ValueError:
            raise ValueError(f"{flag}: {part!r} is not a number") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"{flag}: {part} is outside [{lo:g}, {hi:g}]")
        vals.append(v)
    if not vals:
        raise ValueError(f"{flag}: give at least one value, e.g. {flag} {DEFAULT_GRID[axis][0]:g}")
    return tuple(sorted(set(vals)))


def assign_folds(records: Sequence[dict], k: int) -> List[int]:
    """Fold of each pair: whole scenes (a scene's pairs, one per viewpoint set, share the keyframe
    image, so splitting them would put the same image in two folds) dealt round-robin in order of
    appearance; every fold then holds every viewpoint set. Pairs without a scene are their own group."""
    groups: Dict[Any, int] = {}
    for r in records:
        groups.setdefault(r.get("scene") or ("pair", r.get("id")), len(groups))
    if len(groups) < k:
        raise ValueError(f"{len(groups)} scenes cannot be split into {k} folds (the pairs of a scene stay "
                         f"in one fold): use fewer --folds or more pairs")
    return [groups[r.get("scene") or ("pair", r.get("id"))] % k for r in records]


def _detect(model, image, threshold: float):
    """(detector pass, detections with their index) of one image at score ``threshold``."""
    from ..model.objcdnet import image_to_tensor

    dpass = model.detector([image_to_tensor(image)], score_threshold=threshold)
    det = dict(dpass.detections[0])
    det["index"] = torch.arange(len(det["scores"]))
    return dpass, det


def _kept(det: Dict[str, torch.Tensor], score: float, nms: float) -> Dict[str, torch.Tensor]:
    """The detections a model with this score threshold and class-agnostic NMS keeps: like
    ``objcd eval`` (scores >= threshold of the low-threshold pass; NMS and that filter commute)."""
    from ..model.detector import suppress_across_classes

    keep = det["scores"] >= score
    return suppress_across_classes({k: v[keep] for k, v in det.items()}, nms)


def _with_change_threshold(model, rd, threshold: float):
    """``rd`` with its changes decided at another change threshold (``infer``'s own comparison
    ``distance > threshold`` on the same float32 distances, statuses by the model's ``_changes``;
    the masks are left as inferred, they are not scored here)."""
    d = torch.as_tensor(rd.distances)
    score = d if rd.change_scores is None else torch.as_tensor(rd.change_scores)
    changes = model._changes(rd.keyframe, rd.live, torch.as_tensor(rd.matches),
                             torch.as_tensor(rd.match_confidence), d, score > threshold, score)
    return dataclasses.replace(rd, changes=changes)


def pair_meters(model, s, rec, settings: Sequence[Setting], match_key: str,
                det_threshold: float) -> Dict[Setting, ChangeMeter]:
    """One pair's change counts for every setting (one detector pass per image; each distinct
    kept box set encoded once, ``infer`` once per distinct box sets and match threshold)."""
    F, H = _F(s), _H(s, model.cfg)
    kinds = gt_change_kinds(s, rec)
    raw = [_detect(model, img, det_threshold) for img in (s.image0, s.image1)]
    images = [image_to_tensor(img) for img in (s.image0, s.image1)] if model.cfg.change_pixels else [None, None]
    encoded: Dict[Tuple[int, tuple], Any] = {}
    inferred: Dict[tuple, Any] = {}
    out: Dict[Setting, ChangeMeter] = {}
    for setting in settings:
        score, nms, gamma, ct = setting
        keys = []
        for v, (dpass, det) in enumerate(raw):
            d = _kept(det, score, nms)
            key = (v, tuple(d["index"].tolist()))
            if key not in encoded:
                encoded[key] = model._encode(dpass, 0, d["boxes"], d["labels"], d["scores"], image=images[v])
            keys.append(key)
        ikey = (keys[0], keys[1], gamma)
        if ikey not in inferred:
            rd = model.infer(encoded[keys[1]], encoded[keys[0]], F, H,
                             settings=dataclasses.replace(model.settings(), **{match_key: gamma}))
            inferred[ikey] = (rd, detection_assignment(rd, s))
        rd, assignment = inferred[ikey]
        meter = ChangeMeter()
        score_changes(meter, _with_change_threshold(model, rd, ct), assignment, kinds)
        out[setting] = meter
    return out


def _figures(meter: ChangeMeter) -> Dict[str, Any]:
    p, r, f = meter.prf()
    return {"tp": meter.tp, "fp": meter.fp, "fn": meter.fn, "oov_flagged": meter.oov_flagged,
            "oov_seen": meter.oov_seen, "p": p, "r": r, "f1": f}


def _pool(meters: Sequence[ChangeMeter]) -> ChangeMeter:
    out = ChangeMeter()
    for m in meters:
        out.merge(m)
    return out


def _num(v: float) -> float:
    return -math.inf if v is None or math.isnan(v) else v


def _rank_key(fold_f1: Sequence[float], pooled_f1: float) -> tuple:
    vals = [f for f in fold_f1 if not math.isnan(f)]
    mean = float(np.mean(vals)) if vals else float("nan")
    return (_num(mean), _num(min(vals) if vals else float("nan")), _num(pooled_f1))


def _check_args(data: Path, weights: Path, folds: int, limit: Optional[int]) -> None:
    if not data.is_dir():
        raise FileNotFoundError(f"data folder not found: {data}")
    if not weights.is_file():
        raise FileNotFoundError(f"weights file not found: {weights}")
    if folds < 2:
        raise ValueError(f"--folds must be at least 2, got {folds}")
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be at least 1, got {limit}")


def _ranked_rows(settings: List[Setting], candidates: List[Setting], current: Setting,
                 per_pair: List[Dict[Setting, ChangeMeter]], fold_of: List[int], folds: int) -> List[Dict[str, Any]]:
    """One row per setting (pooled and per-fold figures), best first by the rule; rows keep
    their per-fold meters under ``_fm`` for the out-of-sample check."""
    rows = []
    for setting in settings:
        fm = [_pool([m[setting] for m, f in zip(per_pair, fold_of) if f == k]) for k in range(folds)]
        pooled = _figures(_pool(fm))
        fold_figs = [_figures(m) for m in fm]
        f1s = [f["f1"] for f in fold_figs]
        vals = [f for f in f1s if not math.isnan(f)]
        rows.append({**dict(zip(AXES, setting)), "setting": setting, "in_grid": setting in candidates,
                     "current": setting == current, "pooled": pooled, "folds": fold_figs,
                     "fold_f1_mean": float(np.mean(vals)) if vals else float("nan"),
                     "fold_f1_min": float(min(vals)) if vals else float("nan"),
                     "_key": _rank_key(f1s, pooled["f1"]), "_fm": fm})
    order = sorted(range(len(rows)), key=lambda k: rows[k]["_key"], reverse=True)  # stable: grid order on ties
    rows = [rows[k] for k in order]
    for rank, r in enumerate(rows, 1):
        r["rank"] = rank
    return rows


def _out_of_sample(rows: List[Dict[str, Any]], cur: Dict[str, Any], folds: int) -> Dict[str, Any]:
    """The rule checked out of sample: choose on the other folds, score the held-out one."""
    oos_folds, held, held_cur = [], [], []
    for k in range(folds):
        train = [j for j in range(folds) if j != k]
        best = max((r for r in rows if r["in_grid"]),
                   key=lambda r: _rank_key([r["folds"][j]["f1"] for j in train],
                                           _figures(_pool([r["_fm"][j] for j in train]))["f1"]))
        held.append(best["_fm"][k])
        held_cur.append(cur["_fm"][k])
        oos_folds.append({"fold": k + 1, "chosen": dict(zip(AXES, best["setting"])),
                          "train_f1_mean": float(np.nanmean([best["folds"][j]["f1"] for j in train])),
                          "held_out": best["folds"][k], "current_held_out": cur["folds"][k]})
    return {"folds": oos_folds, "tuned": _figures(_pool(held)), "current": _figures(_pool(held_cur))}


def tune(data: Path, weights: Path, grid: Optional[Dict[str, Sequence[float]]] = None,
         limit: Optional[int] = None, folds: int = 3, progress: bool = True) -> Dict[str, Any]:
    """Every grid setting's change figures (pooled and per fold), the chosen setting, the
    weights' current setting and the out-of-sample check of the rule; see the module docstring."""
    from tqdm import tqdm

    from ..data.dataset import load_dataset
    from ..model.config import ModelConfig
    from ..model.weights import config_path_for

    data, weights = Path(data), Path(weights)
    _check_args(data, weights, folds, limit)
    cfg = ModelConfig.from_file(config_path_for(weights))
    defaults = dict(DEFAULT_GRID, change_threshold=PROBABILITY_CHANGE_GRID) if cfg.change_score == "probability" \
        else DEFAULT_GRID
    grid = {a: tuple(grid[a]) if grid and a in grid else defaults[a] for a in AXES}
    match_key = "sinkhorn_threshold" if cfg.normalization == "sinkhorn_dustbin" else "gamma"
    current: Setting = (float(cfg.score_threshold), float(cfg.class_agnostic_nms), float(getattr(cfg, match_key)),
                        float(cfg.change_threshold))
    ds = load_dataset(data, load_depth=False)
    idx = select_pairs(ds, limit)
    if not idx:
        raise ValueError(f"no pairs in {data}")
    fold_of = assign_folds([ds.records[i] for i in idx], folds)
    candidates: List[Setting] = [tuple(float(x) for x in c) for c in itertools.product(*(grid[a] for a in AXES))]
    settings = candidates + ([current] if current not in candidates else [])
    det_threshold = min(AP_SCORE_THRESHOLD, min(s[0] for s in settings))
    model = load_for_method(weights, cfg.method, {"class_agnostic_nms": 0.0})  # applied per setting here
    t0 = time.perf_counter()
    per_pair: List[Dict[Setting, ChangeMeter]] = []
    with torch.no_grad():
        for i in tqdm(idx, desc="tune", unit="pair", disable=not progress, file=sys.stderr):
            per_pair.append(pair_meters(model, ds[i], ds.records[i], settings, match_key, det_threshold))
    wall = time.perf_counter() - t0
    rows = _ranked_rows(settings, candidates, current, per_pair, fold_of, folds)
    chosen = next(r for r in rows if r["in_grid"])
    cur = next(r for r in rows if r["current"])
    oos = _out_of_sample(rows, cur, folds)
    for r in rows:
        del r["_key"], r["_fm"]
    return {
        "data": str(data), "weights": str(weights), "method": cfg.method, "match_key": match_key,
        "pairs": len(idx), "pair_ids": [ds.records[i].get("id") for i in idx], "fold_of": fold_of,
        "fold_sizes": [fold_of.count(k) for k in range(folds)], "folds": folds,
        "grid": {a: list(grid[a]) for a in AXES}, "detection_threshold": det_threshold,
        "rule": RULE.format(k=folds), "rows": rows, "chosen": chosen, "current": cur,
        "out_of_sample": oos, "wall_s": wall,
    }


def export_line(result: Dict[str, Any], setting: Optional[Dict[str, Any]] = None) -> str:
    """The ``objcd export-model`` command that writes ``setting`` (default: the chosen one)
    into the weights file in place."""
    s = setting or result["chosen"]
    w = result["weights"]
    keys = ("score_threshold", "class_agnostic_nms", result["match_key"], "change_threshold")
    sets = " ".join(f"--set {k}={float(s[a])!r}" for k, a in zip(keys, AXES))  # repr: YAML reads it as a float
    return f"objcd export-model {w} --out {w} {sets}"


def _f(v: Any, nd: int = 3) -> str:
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.{nd}f}"
    return str(v)


def _name(result: Dict[str, Any], axis: str) -> str:
    return result["match_key"] if axis == "gamma" else axis


def _table(result: Dict[str, Any], rows: Sequence[Dict[str, Any]]) -> List[str]:
    k = result["folds"]
    head = ("| rank | score | agn. NMS | " + ("gamma" if result["match_key"] == "gamma" else "sinkhorn thr.")
            + " | change thr. | fold F1 mean | min | " + " | ".join(f"fold {j + 1}" for j in range(k))
            + " | pooled P | R | F1 | tp / fp / fn | |")
    out = [head, "|" + "---|" * (12 + k)]
    for r in rows:
        p = r["pooled"]
        note = ", ".join(n for n, on in (("chosen", r["rank"] == result["chosen"]["rank"]),
                                         ("current", r["current"]), ("not in grid", not r["in_grid"])) if on)
        out.append("| " + " | ".join(
            [str(r["rank"]), f"{r['score_threshold']:g}", f"{r['class_agnostic_nms']:g}", f"{r['gamma']:g}",
             f"{r['change_threshold']:g}", _f(r["fold_f1_mean"]), _f(r["fold_f1_min"])]
            + [_f(f["f1"]) for f in r["folds"]]
            + [_f(p["p"]), _f(p["r"]), _f(p["f1"]), f"{p['tp']} / {p['fp']} / {p['fn']}", note]) + " |")
    return out


def markdown(result: Dict[str, Any]) -> str:
    c, cur, oos = result["chosen"], result["current"], result["out_of_sample"]
    g = result["grid"]
    grid = "; ".join(f"{_name(result, a)} {{{', '.join(f'{v:g}' for v in g[a])}}}" for a in AXES)
    top = result["rows"][:TOP_ROWS]
    if cur["rank"] > TOP_ROWS:
        top = top + [cur]
    out = [
        f"# objcd tune: {result['data']}", "",
        f"Weights `{result['weights']}` ({result['method']}); {result['pairs']} pairs in {result['folds']} folds "
        f"of {' / '.join(map(str, result['fold_sizes']))} pairs (whole scenes, so every viewpoint set is in "
        f"every fold); "
        f"{len(result['rows'])} settings in {result['wall_s']:.0f} s. Grid: {grid}.", "",
        "Object-level change P / R / F1 on detections, scored like `objcd eval` (objects unmatched only "
        "because they are out of the other view are left out). Fold F1: the setting's F1 on one fold; "
        "pooled: on all pairs (in sample).", "",
        f"**Rule**: {result['rule']}.", "",
        f"**Chosen**: score_threshold {c['score_threshold']:g}, class_agnostic_nms {c['class_agnostic_nms']:g}, "
        f"{result['match_key']} {c['gamma']:g}, change_threshold {c['change_threshold']:g}: fold F1 mean "
        f"{_f(c['fold_f1_mean'])} (min {_f(c['fold_f1_min'])}), pooled F1 {_f(c['pooled']['f1'])}.",
        f"**Current** (the weights' settings): score_threshold {cur['score_threshold']:g}, class_agnostic_nms "
        f"{cur['class_agnostic_nms']:g}, {result['match_key']} {cur['gamma']:g}, change_threshold "
        f"{cur['change_threshold']:g}: fold F1 mean {_f(cur['fold_f1_mean'])} (min {_f(cur['fold_f1_min'])}), "
        f"pooled F1 {_f(cur['pooled']['f1'])}; rank {cur['rank']} of {len(result['rows'])}.", "",
        "Ship it (writes the settings into the weights file in place; a run folder or checkpoint works "
        "as the source too):", "", "```", export_line(result), "```", "",
        f"**Out-of-sample check of the rule** (choose on {_folds_text(result['folds'] - 1)}, score the held-out "
        f"one): pooled held-out F1 {_f(oos['tuned']['f1'])} (P {_f(oos['tuned']['p'])}, R "
        f"{_f(oos['tuned']['r'])}) against {_f(oos['current']['f1'])} for the current setting on the same "
        "folds. If this gain over the current setting is much smaller than the in-sample one (pooled F1 of "
        "the chosen and the current setting above), the grid is fitting noise.", "",
        "| held-out fold | chosen on the others (score, NMS, match, change) | their mean F1 | held-out F1 "
        "| current's held-out F1 |", "|---|---|---|---|---|"]
    for f in oos["folds"]:
        s = f["chosen"]
        out.append(f"| {f['fold']} | {s['score_threshold']:g}, {s['class_agnostic_nms']:g}, {s['gamma']:g}, "
                   f"{s['change_threshold']:g} | {_f(f['train_f1_mean'])} | {_f(f['held_out']['f1'])} | "
                   f"{_f(f['current_held_out']['f1'])} |")
    out += ["", f"Settings by the rule (top {min(TOP_ROWS, len(result['rows']))}; all in results.csv):", ""]
    out += _table(result, top)
    return "\n".join(out) + "\n"


CSV_FIELDS = ["rank", "score_threshold", "class_agnostic_nms", "match_threshold", "change_threshold", "in_grid",
              "current", "chosen", "fold_f1_mean", "fold_f1_min", "change_p", "change_r", "change_f1", "tp", "fp",
              "fn", "oov_flagged", "oov_seen"]


def write_csv(result: Dict[str, Any], path: Path) -> None:
    k = result["folds"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS + [f"fold{j + 1}_{x}" for j in range(k) for x in ("f1", "tp", "fp", "fn")])
        for r in result["rows"]:
            p = r["pooled"]
            w.writerow([r["rank"], f"{r['score_threshold']:g}", f"{r['class_agnostic_nms']:g}", f"{r['gamma']:g}",
                        f"{r['change_threshold']:g}", int(r["in_grid"]), int(r["current"]),
                        int(r["rank"] == result["chosen"]["rank"]), _f(r["fold_f1_mean"], 4), _f(r["fold_f1_min"], 4),
                        _f(p["p"], 4), _f(p["r"], 4), _f(p["f1"], 4), p["tp"], p["fp"], p["fn"], p["oov_flagged"],
                        p["oov_seen"]]
                       + [x for fo in r["folds"] for x in (_f(fo["f1"], 4), fo["tp"], fo["fp"], fo["fn"])])


def _jsonable(x: Any) -> Any:
    if isinstance(x, float):
        return None if math.isnan(x) else x
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def write_report(result: Dict[str, Any], out: Path) -> Dict[str, Path]:
    """results.md, results.csv (every setting) and results.json (everything) in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "results.md", "csv": out / "results.csv", "json": out / "results.json"}
    paths["md"].write_text(markdown(result))
    write_csv(result, paths["csv"])
    doc = dict(result, export_command=export_line(result))
    paths["json"].write_text(json.dumps(_jsonable(doc), indent=1) + "\n")
    return paths


def summary(result: Dict[str, Any], rows: int = 5) -> str:
    """What ``objcd tune`` prints: the rule, the head of the table, current and chosen, the line to ship."""
    oos = result["out_of_sample"]
    lines = [f"{result['pairs']} pairs, {result['folds']} folds of {'/'.join(map(str, result['fold_sizes']))}, "
             f"{len(result['rows'])} settings in {result['wall_s']:.0f} s",
             f"rule: {result['rule']}"]
    lines += _table(result, result["rows"][:rows] + ([] if result["current"]["rank"] <= rows else [result["current"]]))
    c, cur = result["chosen"], result["current"]
    lines += [f"chosen: fold F1 mean {_f(c['fold_f1_mean'])} (min {_f(c['fold_f1_min'])}), pooled F1 "
              f"{_f(c['pooled']['f1'])}; current settings: fold F1 mean {_f(cur['fold_f1_mean'])} "
              f"(min {_f(cur['fold_f1_min'])}), pooled F1 {_f(cur['pooled']['f1'])} (rank {cur['rank']})",
              f"out of sample (choose on {_folds_text(result['folds'] - 1)}, score the other): F1 "
              f"{_f(oos['tuned']['f1'])} tuned vs {_f(oos['current']['f1'])} current",
              "ship it: " + export_line(result)]
    return "\n".join(lines)
