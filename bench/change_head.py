"""The change head's CPU time per frame (issue 16, item 1): for each model file, the head's
share of a live frame at the node's 640x360: the objects' pixel patches (``roi_pixels`` at the
model's ``change_pixel_size``, when its head embeds pixels) plus one change-head batch over the
matched pairs, on one thread; median over repeats, ratio against the first model file,
measured in the same run.

    PYTHONPATH=. python bench/change_head.py --weights A.safetensors,B.safetensors [--objects 24 --repeats 200]
"""
from __future__ import annotations

import argparse
import time
from typing import Dict, List

import numpy as np
import torch


def frame_ms(model, objects: int, repeats: int, seed: int = 0) -> Dict[str, float]:
    """Median ms of the change head's share of one 640x360 frame with ``objects`` matched pairs."""
    from objcd_ros.model.change_net import roi_pixels

    g = torch.Generator().manual_seed(seed)
    image = torch.rand(3, 360, 640, generator=g)
    xy = torch.rand(objects, 2, generator=g) * torch.tensor([560.0, 300.0])
    wh = 8 + torch.rand(objects, 2, generator=g) * torch.tensor([72.0, 52.0])
    boxes = torch.cat([xy, xy + wh], 1)
    C = int(model.detector.out_channels)
    O1, O2 = torch.randn(objects, C, 7, 7, generator=g), torch.randn(objects, C, 7, 7, generator=g)
    net, cfg = model.change_net.eval(), model.cfg
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            P1 = P2 = None
            if cfg.change_pixels:
                P1 = roi_pixels(image, boxes, cfg.change_pixel_size)  # the live frame's patches
                P2 = P1.flip(0)  # the keyframe's are stored with its encoding
            net(O1, O2, P1, P2, boxes, boxes.flip(0))  # the boxes: used by a change combiner
            times.append(time.perf_counter() - t0)
    return {"ms": 1000.0 * float(np.median(times)), "p90_ms": 1000.0 * float(np.percentile(times, 90))}


def main(argv: List[str] = None) -> int:
    from objcd_ros.model.weights import load

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True, help="model files, comma-separated; the first is the baseline")
    ap.add_argument("--objects", type=int, default=24, help="matched pairs per frame (default 24)")
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = None
    for w in args.weights.split(","):
        m = load(w)
        r = frame_ms(m, args.objects, args.repeats)
        base = base or r["ms"]
        print(f"{w}: head {m.cfg.change_head} features {m.cfg.change_features} pixels "
              f"{m.cfg.change_pixel_size if m.cfg.change_pixels else 'off'}: {r['ms']:.2f} ms per frame "
              f"(p90 {r['p90_ms']:.2f}), x{r['ms'] / base:.2f} of the first")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
