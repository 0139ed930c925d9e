"""Benchmark: OBJ-CDNet inference time per frame pair at 640x360 for each backbone.

Random weights (nothing is downloaded), so the detector's score threshold is 0 and
each view keeps ``--objects`` detections, a street-scene object count. Two timings
per backbone, both median of ``--repeats`` after two warm-ups:
  full:  infer(live, keyframe_image, F)   (detects and encodes both images)
  reuse: infer(live, encoded_keyframe, F) (keyframe encoded once, reused)
  given: both views with given boxes (no RPN / box head; keyframe reused), which
         does not depend on what a random-weight detector happens to find

    PYTHONPATH=. python bench/model_bench.py [--threads 2] [--backbones tiny resnet18 ...]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def _pair(w: int, h: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 120, np.uint8)
    for _ in range(25):  # textured rectangles
        x0, y0 = int(rng.integers(0, w - 60)), int(rng.integers(0, h - 60))
        bw, bh = int(rng.integers(15, 60)), int(rng.integers(15, 60))
        img[y0:y0 + bh, x0:x0 + bw] = rng.integers(0, 255, (bh, bw, 3), dtype=np.uint8)
    live = np.roll(img, 8, axis=1)
    K = np.array([[500.0, 0, w / 2], [0, 500, h / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [-0.3, 0, 0.1]
    return img, live, K, T


def _boxes(w: int, h: int, k: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.random((k, 2)) * [w - 80, h - 80]
    return np.concatenate([xy, xy + rng.uniform(20, 80, (k, 2))], 1).astype(np.float32)


def _time(fn, repeats: int) -> float:
    for _ in range(2):  # warm-up: first calls pay for allocator and oneDNN set-up
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> int:
    import torch

    from objcd_ros.geometry import fundamental_from_poses
    from objcd_ros.model import BACKBONES, ModelConfig, OBJCDNet

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backbones", nargs="*", default=list(BACKBONES), choices=BACKBONES)
    ap.add_argument("--method", default="egmnet_dt")
    ap.add_argument("--objects", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    key, live, K, T = _pair(args.width, args.height)
    F = fundamental_from_poses(K, K, T)
    print(f"{args.width}x{args.height}, threads={args.threads}, method={args.method}, "
          f"{args.objects} detections per view, median of {args.repeats}")
    print(f"{'backbone':<22} {'params M':>8} {'full s':>8} {'reuse s':>8} {'ratio':>6} {'objects k/l':>11} "
          f"{'given s':>8}")
    boxes = _boxes(args.width, args.height, args.objects)
    for name in args.backbones:
        cfg = ModelConfig(backbone=name, method=args.method, score_threshold=0.0,
                          detections_per_image=args.objects, min_size=args.height, max_size=args.width)
        model = OBJCDNet(cfg).eval()
        params = sum(p.numel() for p in model.parameters()) / 1e6
        full = _time(lambda: model.infer(live, key, F), args.repeats)
        kv = model.encode(key)
        reuse = _time(lambda: model.infer(live, kv, F), args.repeats)
        r = model.infer(live, kv, F)
        kg = model.encode(key, boxes=boxes)
        given = _time(lambda: model.infer(model.encode(live, boxes=boxes), kg, F), args.repeats)
        print(f"{name:<22} {params:>8.1f} {full:>8.3f} {reuse:>8.3f} {full / reuse:>5.2f}x "
              f"{len(r.keyframe):>5}/{len(r.live):<5} {given:>8.3f}")
        del model
    return 0


if __name__ == "__main__":
    sys.exit(main())
