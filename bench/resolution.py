"""Detector at the node's resolution (issue 16, items 2 and 4): the shipped detector on 640x360
frames of the held-out town at several input short sides: class-agnostic recall of ground-truth
boxes of at least 16 px height, precision, and the detector's time per frame (ratios against the
shipped 256 px short side, measured in the same run).

    PYTHONPATH=. python bench/resolution.py --frames 24 --sizes 256,360,448
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="live frames (viewpoint sets 1-4 of the held-out town)")
    ap.add_argument("--sizes", default="256,360", help="detector input short sides (max side 16:9 of it)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--min-height", type=float, default=16.0)
    args = ap.parse_args()
    from objcd_ros.data.generator import SynthConfig, generate_pairs
    from objcd_ros.model import load_default
    from objcd_ros.model.objcdnet import OBJCDNet
    from objcd_ros.train.metrics import assign_detections

    torch.set_num_threads(args.threads)
    frames = [s for s in generate_pairs(2, args.frames, (1, 2, 3, 4), SynthConfig(width=640, height=360, town=2),
                                        100000)]
    base = load_default()
    rows = []
    for size in [int(x) for x in args.sizes.split(",")]:
        cfg = dataclasses.replace(base.cfg, min_size=size, max_size=int(round(size * 640 / 360)) + 1)
        model = OBJCDNet(cfg, load_pretrained=False)
        model.load_state_dict(base.state_dict())
        model.eval()
        tp = fp = n_gt = 0
        ts = []
        for s in frames:
            t0 = time.perf_counter()
            ev = model.encode(s.image1)
            ts.append(time.perf_counter() - t0)
            big = (s.boxes1[:, 3] - s.boxes1[:, 1]) >= args.min_height
            a = assign_detections(ev.boxes.numpy(), ev.scores.numpy(), s.boxes1)
            n_gt += int(big.sum())
            tp += int(sum(1 for g in a if g >= 0 and big[g]))
            false = a < 0
            ign = getattr(s, "ignore1", None)
            if ign is not None and len(ign) and false.any():  # a box on an ignore region is neither
                false[false] = assign_detections(ev.boxes.numpy()[false], ev.scores.numpy()[false], ign) < 0
            fp += int(false.sum())
        rows.append((size, tp / max(n_gt, 1), tp / max(tp + fp, 1), 1000 * float(np.median(ts))))
    ref = rows[0][3]
    print(f"| input short side | recall (gt >= {args.min_height:g} px high) | precision | detector ms / frame | "
          f"vs {rows[0][0]} |")
    print("|---|---|---|---|---|")
    for size, r, p, ms in rows:
        print(f"| {size} | {r:.3f} | {p:.3f} | {ms:.0f} | {ms / ref:.2f}x |")
    print(f"({len(frames)} frames of 640x360, held-out town 2, score threshold {base.cfg.score_threshold}, "
          f"class-agnostic NMS {base.cfg.class_agnostic_nms}; a detection is a true positive at IoU >= 0.5 "
          f"with any ground-truth box, counted in recall when that box is >= {args.min_height:g} px high)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
