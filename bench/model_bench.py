"""Benchmark: OBJ-CDNet inference time per frame pair at 640x360 for each backbone.

Random weights (nothing is downloaded), so the detector's score threshold is 0 and
each view keeps ``--objects`` detections, a street-scene object count. Two timings
per backbone, both median of ``--repeats`` after two warm-ups:
  full:  infer(live, keyframe_image, F)   (detects and encodes both images)
  reuse: infer(live, encoded_keyframe, F) (keyframe encoded once, reused)
  given: both views with given boxes (no RPN / box head; keyframe reused), which
         does not depend on what a random-weight detector happens to find

    PYTHONPATH=. python bench/model_bench.py [--threads 2] [--backbones tiny resnet18 ...]

``--train-step``: seconds per 2-pair training step at 512x256 instead, for the
ImageNet MobileNetV2 as the model had it before issue 8 (torchvision's FPN on two
stride-32 maps, default heads, min_size 360: the baseline, rebuilt here) against
the corrected one (strides 8/16/32, small heads, native size) and ``tiny``.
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
    ap.add_argument("--train-step", action="store_true", help="time training steps instead (see above)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.train_step:
        return train_step_bench(args.repeats)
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


def _old_mobilenet(model) -> None:
    """Swap in the pre-issue-8 MobileNetV2 detector: torchvision's extractor and heads, min_size 360."""
    from torchvision.models import mobilenet_v2
    from torchvision.models.detection import FasterRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.backbone_utils import _mobilenet_extractor
    from torchvision.ops import MultiScaleRoIAlign
    from torchvision.ops.misc import FrozenBatchNorm2d

    from objcd_ros.model.backbones import load_mobilenet_v2_imagenet

    net = mobilenet_v2(norm_layer=FrozenBatchNorm2d)
    load_mobilenet_v2_imagenet(net)
    bb = _mobilenet_extractor(net, True, 6)
    sizes = ((32, 64, 128, 256, 512),) * 3
    model.detector.rcnn = FasterRCNN(bb, num_classes=len(model.cfg.classes) + 1, min_size=360, max_size=640,
                                     rpn_anchor_generator=AnchorGenerator(sizes, ((0.5, 1.0, 2.0),) * 3),
                                     box_roi_pool=MultiScaleRoIAlign(["0", "1"], 7, 2), rpn_post_nms_top_n_test=300)
    from objcd_ros.model.attention import ObjectAttention
    from objcd_ros.model.change_net import ChangeNet
    from objcd_ros.model.matching import GraphMatcher

    C = bb.out_channels
    model.detector.out_channels = C
    model.attention, model.matcher = ObjectAttention(C), GraphMatcher(C, model.cfg)
    model.change_net = ChangeNet(C, model.cfg.change_hidden)


def train_step_bench(repeats: int) -> int:
    import torch

    from objcd_ros.data import CATEGORIES
    from objcd_ros.data.generator import SynthConfig, generate_pairs
    from objcd_ros.model import ModelConfig, OBJCDNet
    from objcd_ros.train.batch import training_pair

    pairs = [training_pair(s) for s in generate_pairs(0, 2, (2,), SynthConfig(width=512, height=256))]
    rows = []
    for label, backbone, old in (("mobilenet_v2 before (baseline)", "mobilenet_v2_imagenet", True),
                                 ("mobilenet_v2 corrected", "mobilenet_v2_imagenet", False), ("tiny", "tiny", False)):
        torch.manual_seed(0)
        model = OBJCDNet(ModelConfig(backbone=backbone, classes=list(CATEGORIES), min_size=256, max_size=512)).train()
        if old:
            _old_mobilenet(model)
        opt = torch.optim.Adam(model.param_groups())

        def step() -> None:
            opt.zero_grad()
            model(pairs)["loss"].backward()
            opt.step()

        params = sum(p.numel() for p in model.parameters()) / 1e6
        rows.append((label, params, _time(step, repeats)))
    base = rows[0][2]
    print(f"{'model':<32} {'params M':>8} {'s/step':>8} {'vs baseline':>11}")
    for label, params, t in rows:
        print(f"{label:<32} {params:>8.1f} {t:>8.2f} {base / t:>10.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
