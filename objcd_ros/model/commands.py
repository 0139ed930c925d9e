"""``objcd detect-changes``: run OBJ-CDNet on one image pair and print the changes as JSON."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    """Add the model subcommands."""
    p = sub.add_parser("detect-changes", help="object-level changes between a live frame and a keyframe",
                       description="Run OBJ-CDNet on LIVE and KEYFRAME and print per-object changes as JSON. "
                                   "F (x_live^T F x_keyframe = 0) comes from --fundamental (a JSON file "
                                   "holding a 3x3 list or {\"F\": ...}) or is estimated from the images.")
    p.add_argument("live")
    p.add_argument("keyframe")
    p.add_argument("--weights", required=True, help="model .safetensors (config: the .yaml beside it)")
    p.add_argument("--config", help="model config YAML overriding the one beside the weights")
    p.add_argument("--fundamental", help="JSON file with F; default: estimate it from the two images")
    p.add_argument("--live-mask", help="write the live change mask (PNG) here")
    p.add_argument("--keyframe-mask", help="write the keyframe change mask (PNG) here")
    p.set_defaults(func=_detect_changes)


def _fundamental(args: argparse.Namespace, live: np.ndarray, key: np.ndarray):
    if args.fundamental:
        with open(args.fundamental) as f:
            data = json.load(f)
        F = np.asarray(data["F"] if isinstance(data, dict) else data, dtype=np.float64)
        if F.shape != (3, 3):
            raise ValueError(f"{args.fundamental}: F must be 3x3, got shape {F.shape}")
        return F, "file"
    from ..geometry import estimate_fundamental

    est = estimate_fundamental(key, live)  # image 0 = keyframe, image 1 = live
    return (est.F, "estimated") if est.ok else (None, f"none ({est.reason})")


def _detect_changes(args: argparse.Namespace) -> int:
    import cv2

    from ..imageio import read_image
    from .weights import load

    live, key = read_image(args.live), read_image(args.keyframe)
    model = load(args.weights, args.config)
    F, source = _fundamental(args, live, key)
    r = model.infer(live, key, F)
    num = lambda x: None if x is None or (isinstance(x, float) and math.isnan(x)) else x  # noqa: E731
    box = lambda b: None if b is None else [round(float(v), 1) for v in b]  # noqa: E731
    out = {"F_source": source, "method": r.method, "live_objects": len(r.live), "keyframe_objects": len(r.keyframe),
           "changes": [{"status": c.status.name, "live_index": c.live_index, "keyframe_index": c.keyframe_index,
                        "live_box": box(c.live_box), "keyframe_box": box(c.keyframe_box),
                        "live_class": c.live_class, "keyframe_class": c.keyframe_class,
                        "confidence": round(c.confidence, 4), "distance": num(c.distance)} for c in r.changes]}
    for path, mask in ((args.live_mask, r.live_mask), (args.keyframe_mask, r.keyframe_mask)):
        if path and not cv2.imwrite(path, mask):
            raise ValueError(f"cannot write mask {path!r}")
    print(json.dumps(out, indent=2))
    return 0
