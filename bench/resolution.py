"""Detector at the node's resolution (issue 16, items 2 and 4): a detector on 640x360 frames of
the held-out town (rendered like the synth-bag drives) at several input short sides:
class-agnostic recall of ground-truth boxes of at least 16 px height and precision at the
model's own score threshold, the best recall at precision >= 0.85 over score thresholds,
recall per class, and the detector's time per frame (ratios against the first size and the
first weights, measured in the same run).

    PYTHONPATH=. python bench/resolution.py --frames 48 --sizes 256,360 [--weights A.safetensors,B.safetensors]
        [--set rpn_post_nms_test=300 ...]
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Dict, List, Tuple

import numpy as np
import torch

SCORES = np.round(np.arange(0.05, 0.96, 0.05), 2)


def _frame_hits(model, s, min_height: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """(scores, is true (any gt), is on an ignore region, gt index per detection, seconds) of one frame."""
    from objcd_ros.train.metrics import assign_detections

    t0 = time.perf_counter()
    ev = model.encode(s.image1)
    dt = time.perf_counter() - t0
    boxes, scores = ev.boxes.numpy(), ev.scores.numpy()
    a = assign_detections(boxes, scores, s.boxes1)
    ign = np.zeros(len(a), bool)
    if s.ignore1 is not None and len(s.ignore1) and (a < 0).any():  # a box on an ignore region is neither
        ign[a < 0] = assign_detections(boxes[a < 0], scores[a < 0], s.ignore1) >= 0
    return scores, a >= 0, ign, a, dt


def measure(model, frames, min_height: float, own_score: float) -> Dict[str, object]:
    """Recall / precision at ``own_score``, best recall at P >= 0.85, per-class recall, median ms."""
    per_thr = {float(t): [0, 0] for t in SCORES}  # tp on big gt, fp
    own = [0, 0]
    cls_hit: Dict[int, List[int]] = {}
    n_gt, ts = 0, []
    for s in frames:
        scores, true, ign, a, dt = _frame_hits(model, s, min_height)
        ts.append(dt)
        big = (s.boxes1[:, 3] - s.boxes1[:, 1]) >= min_height
        n_gt += int(big.sum())
        hit_big = np.array([g >= 0 and big[g] for g in a], bool)
        for t, acc in list(per_thr.items()) + [(own_score, own)]:
            keep = scores >= t
            acc[0] += int((hit_big & keep).sum())
            acc[1] += int((~true & ~ign & keep).sum())
        found = set(int(g) for g, sc in zip(a, scores) if g >= 0 and sc >= own_score)
        for g in np.flatnonzero(big):
            c = cls_hit.setdefault(int(s.labels1[g]), [0, 0])
            c[0] += int(g) in found
            c[1] += 1
    best = max([tp / max(n_gt, 1) for tp, fp in per_thr.values() if tp / max(tp + fp, 1) >= 0.85], default=0.0)
    best_thr = [t for t, (tp, fp) in per_thr.items() if tp / max(tp + fp, 1) >= 0.85 and tp / max(n_gt, 1) == best]
    return {"recall": own[0] / max(n_gt, 1), "precision": own[0] / max(own[0] + own[1], 1), "best_recall": best,
            "best_thr": best_thr[0] if best_thr else float("nan"), "ms": 1000 * float(np.median(ts)),
            "classes": cls_hit, "n_gt": n_gt}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="live frames (viewpoint sets 1-4 of the held-out town)")
    ap.add_argument("--sizes", default="256,360", help="detector input short sides (max side 16:9 of it)")
    ap.add_argument("--weights", default="", help="comma-separated model files (default: the shipped model); "
                    "FILE+key=value+... gives that entry its own detector settings (shipped+rpn_post_nms_test=300)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--min-height", type=float, default=16.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a detector setting for every model, e.g. rpn_post_nms_test=300 (repeatable)")
    args = ap.parse_args()
    import yaml

    sets = {k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in args.set)}
    from objcd_ros.data.generator import SynthConfig, generate_pairs
    from objcd_ros.model import load_default
    from objcd_ros.model.objcdnet import OBJCDNet
    from objcd_ros.model.weights import load as load_weights

    torch.set_num_threads(args.threads)
    frames = list(generate_pairs(2, args.frames, (1, 2, 3, 4), SynthConfig(width=640, height=360, town=2), 100000))
    names = [w for w in args.weights.split(",") if w] or ["shipped"]
    rows = []
    for name in names:
        path, *extra = name.split("+")  # "FILE+key=value+...": this entry's own settings
        base = load_default() if path == "shipped" else load_weights(path)
        own = {**sets, **{k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in extra)}}
        for size in [int(x) for x in args.sizes.split(",")]:
            cfg = dataclasses.replace(base.cfg, min_size=size, max_size=int(round(size * 640 / 360)) + 1,
                                      score_threshold=float(SCORES[0]), **own)
            model = OBJCDNet(cfg, load_pretrained=False)
            model.load_state_dict(base.state_dict())
            model.eval()
            rows.append((name, size, measure(model, frames, args.min_height, base.cfg.score_threshold)))
    ref = rows[0][2]["ms"]
    print(f"| weights | input short side | recall (gt >= {args.min_height:g} px high) | precision | "
          f"best recall at P >= 0.85 (score thr.) | detector ms / frame | vs first |")
    print("|---|---|---|---|---|---|---|")
    for name, size, m in rows:
        print(f"| {name} | {size} | {m['recall']:.3f} | {m['precision']:.3f} | {m['best_recall']:.3f} "
              f"({m['best_thr']:g}) | {m['ms']:.0f} | {m['ms'] / ref:.2f}x |")
    classes = base.cfg.classes
    ids = sorted({c for _, _, m in rows for c in m["classes"]})
    print("\nrecall per class at the model's score threshold (ground-truth boxes >= "
          f"{args.min_height:g} px high; count in brackets)\n")
    print("| weights | side | " + " | ".join(f"{classes[c] if 0 <= c < len(classes) else c}" for c in ids) + " |")
    print("|---|---|" + "---|" * len(ids))
    for name, size, m in rows:
        cells = [f"{m['classes'][c][0] / m['classes'][c][1]:.2f} ({m['classes'][c][1]})" if c in m["classes"] else "-"
                 for c in ids]
        print(f"| {name} | {size} | " + " | ".join(cells) + " |")
    print(f"\n({len(frames)} frames of 640x360, held-out town 2, {rows[0][2]['n_gt']} ground-truth boxes >= "
          f"{args.min_height:g} px; a detection is true at IoU >= 0.5 with any ground-truth box, one on an ignore "
          f"region is neither; recall counts ground-truth boxes >= {args.min_height:g} px high; scores swept "
          f"{SCORES[0]:g}-{SCORES[-1]:g} for the best recall at precision >= 0.85)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
