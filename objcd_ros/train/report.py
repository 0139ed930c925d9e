"""Write ``objcd eval`` results: results.md (tables beside the paper's), results.csv, results.png."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

#: the paper's Table I (matching accuracy, CARLA-OBJCD, sets 1-4) and Table II (attention mIoU, detected boxes)
PAPER_ACC = {"nn": [0.770, 0.645, 0.644, 0.581], "gmn": [0.756, 0.665, 0.666, 0.625],
             "enn": [0.761, 0.662, 0.662, 0.643], "egmnet_fc": [0.751, 0.738, 0.736, 0.753],
             "egmnet_dt": [0.760, 0.746, 0.747, 0.760]}
PAPER_MIOU = {"nn": [0.552, 0.539, 0.539, 0.535], "enn": [0.534, 0.518, 0.520, 0.518],
              "gmn": [0.566, 0.546, 0.554, 0.542], "egmnet_dt": [0.577, 0.531, 0.584, 0.533]}
CSV_FIELDS = ["method", "set", "pairs", "acc_gt", "acc_det", "ap50", "map50", "miou_det", "miou_gt", "change_p",
              "change_r", "change_f1", "oov_flagged", "oov_seen", "gate_p_true", "gate_p_wrong", "latency_ms",
              "coco_p50", "coco_r50", "coco_f1_50",
              "cn_pairs", "cn_changed", "cn_auc", "cn_auc_same", "cn_p", "cn_r", "cn_r_at_p80", "cn_r_same"]


def _f(v: Any, nd: int = 3) -> str:
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.{nd}f}"
    return str(v)


def _paper(table: Dict[str, List[float]], method: str, s: Any) -> str:
    if method in table and isinstance(s, int) and 1 <= s <= 4:
        return f"{table[method][s - 1]:.3f}"
    return "-"


def write_csv(rows: Sequence[Dict[str, Any]], path: Path) -> None:
    classes = sorted({c for r in rows for c in r.get("ap50_per_class", {})})
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS + [f"ap50_{c}" for c in classes])
        for r in rows:
            w.writerow([_f(r.get(k, float("nan")), 4) for k in CSV_FIELDS] + [_f(r["ap50_per_class"].get(c, float("nan")), 4)
                                                            for c in classes])


def markdown(rows: Sequence[Dict[str, Any]], title: str = "objcd eval") -> str:
    out = [f"# {title}", "",
           "Matching accuracy: the paper's metric (unmatched pairs included). `gt`: on ground-truth boxes "
           "(the paper's Table I setting); `det`: on detections assigned to ground truth by IoU >= 0.5, "
           "an undetected object or a false detection counts as a wrong pair. mIoU: change masks, "
           "mean of the changed / unchanged IoU (Table II; the paper's bracketed values use gt boxes). "
           "Change P/R/F1: object level on detections; objects unmatched only because they are out of the "
           "other view are left out and reported as `oov flagged / seen`. Latency: median `infer` on "
           "detections (first pairs of each set).", "",
           "| method | set | pairs | acc gt | paper | acc det | AP50 | mAP50 | mIoU det | paper | mIoU gt "
           "| change P | R | F1 | oov flagged/seen | gate p true / wrong | latency ms |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append("| " + " | ".join([
            r["method"], str(r["set"]), str(r["pairs"]), _f(r["acc_gt"]), _paper(PAPER_ACC, r["method"], r["set"]),
            _f(r["acc_det"]), _f(r["ap50"]), _f(r["map50"]), _f(r["miou_det"]),
            _paper(PAPER_MIOU, r["method"], r["set"]), _f(r["miou_gt"]), _f(r["change_p"]), _f(r["change_r"]),
            _f(r["change_f1"]), f"{r['oov_flagged']}/{r['oov_seen']}",
            f"{_f(r['gate_p_true'])} / {_f(r['gate_p_wrong'])}", _f(r["latency_ms"], 0)]) + " |")
    out += ["", "Change network on the correctly matched pairs of ground-truth boxes (its own task): ROC AUC of "
            "its score, changed vs unchanged (all; same-category replacements), CHANGED precision / recall at "
            "the model's threshold, the best recall at precision >= 0.8.", "",
            "| method | set | pairs | changed | AUC | AUC same cat. | P | R | R same cat. | R at P >= 0.8 |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append("| " + " | ".join([r["method"], str(r["set"]), str(r["cn_pairs"]), str(r["cn_changed"])]
                                     + [_f(r[k]) for k in ("cn_auc", "cn_auc_same", "cn_p", "cn_r", "cn_r_same",
                                                            "cn_r_at_p80")]) + " |")
    classes = sorted({c for r in rows for c in r.get("ap50_per_class", {})})
    alls = [r for r in rows if r["set"] == "all"]
    if classes and alls:
        out += ["", "Detector AP50 per class (all sets):", "",
                "| method | " + " | ".join(classes) + " |", "|---|" + "---|" * len(classes)]
        for r in alls:
            out.append(f"| {r['method']} | " + " | ".join(_f(r["ap50_per_class"].get(c, float("nan")))
                                                      for c in classes) + " |")
    from .coco_metrics import markdown_section

    out += markdown_section(rows)
    return "\n".join(out) + "\n"


def plot(rows: Sequence[Dict[str, Any]], path: Path, key: str = "acc_gt") -> None:
    """PNG of ``key`` against viewpoint set, one line per method (OpenCV drawing)."""
    import cv2

    Wd, Ht, L, R, T, B = 640, 400, 70, 170, 40, 50
    img = np.full((Ht, Wd, 3), 255, np.uint8)
    sets = sorted({r["set"] for r in rows if isinstance(r["set"], int)})
    cv2.rectangle(img, (L, T), (Wd - R, Ht - B), (0, 0, 0), 1)
    cv2.putText(img, f"{key} vs viewpoint set", (L, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    sx = lambda i: int(L + (Wd - R - L) * (i + 0.5) / max(len(sets), 1))  # noqa: E731
    sy = lambda v: int(Ht - B - (Ht - B - T) * v)  # noqa: E731
    for v in np.linspace(0, 1, 6):
        cv2.line(img, (L - 4, sy(v)), (L, sy(v)), (0, 0, 0), 1)
        cv2.putText(img, f"{v:.1f}", (L - 40, sy(v) + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, s in enumerate(sets):
        cv2.putText(img, f"#{s}", (sx(i) - 10, Ht - B + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    colours = [(200, 60, 30), (30, 140, 30), (30, 30, 200), (160, 30, 160), (20, 150, 200), (90, 90, 90)]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for k, m in enumerate(methods):
        col = colours[k % len(colours)]
        pts = [(sx(i), sy(r[key])) for i, s in enumerate(sets) for r in rows
               if r["method"] == m and r["set"] == s and not math.isnan(r[key])]
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, col, -1, cv2.LINE_AA)
        cv2.line(img, (Wd - R + 15, T + 20 + 22 * k), (Wd - R + 40, T + 20 + 22 * k), col, 2)
        cv2.putText(img, m, (Wd - R + 45, T + 25 + 22 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")


def write_report(rows: Sequence[Dict[str, Any]], out: Path, title: str = "objcd eval") -> Dict[str, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "results.md", "csv": out / "results.csv", "png": out / "results.png"}
    paths["md"].write_text(markdown(rows, title))
    write_csv(rows, paths["csv"])
    plot(rows, paths["png"])
    return paths
