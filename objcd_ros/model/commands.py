"""``objcd detect-changes``: run OBJ-CDNet on one image pair and print the changes as JSON."""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    """Add the model subcommands."""
    p = sub.add_parser("detect-changes", help="object-level changes between a keyframe and a live frame",
                       description="Run OBJ-CDNet on KEYFRAME and LIVE (keyframe first, as everywhere in objcd) "
                                   "and print per-object changes as JSON. "
                                   "F (x_live^T F x_keyframe = 0) comes from --fundamental (a JSON file "
                                   "holding a 3x3 list or {\"F\": ...}) or is estimated from the images.")
    p.add_argument("keyframe", help="the map keyframe image (PNG / JPEG)")
    p.add_argument("live", help="the live image (PNG / JPEG)")
    p.add_argument("--weights", default=None,
                   help="model .safetensors, config .yaml beside it (default: the shipped model)")
    p.add_argument("--config", help="model config YAML overriding the one beside the weights")
    p.add_argument("--fundamental", help="JSON file with F; default: estimate it from the two images")
    p.add_argument("--live-mask", help="write the live change mask (PNG) here")
    p.add_argument("--keyframe-mask", help="write the keyframe change mask (PNG) here")
    p.add_argument("--debug", metavar="OUT.png",
                   help="write the debug view here (keyframe left, live right, boxes by status): the node's "
                        "debug_image for these two files")
    p.set_defaults(func=_detect_changes)


def _read_fundamental(path: str) -> np.ndarray:
    """F from a JSON file (a 3x3 list or {"F": 3x3}); every problem is a ValueError naming the file."""
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"--fundamental file not found: {path}") from None
    except OSError as exc:
        raise ValueError(f"cannot read --fundamental file {path}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        if "F" not in data:
            raise ValueError(f"{path}: expected a 3x3 list or an object with key \"F\", "
                             f"got keys {sorted(data)}")
        data = data["F"]
    try:
        F = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: F must be a 3x3 list of numbers") from None
    if F.shape != (3, 3):
        raise ValueError(f"{path}: F must be 3x3, got shape {F.shape}")
    if not np.all(np.isfinite(F)):
        raise ValueError(f"{path}: F contains NaN or infinity")
    if not np.any(F):
        raise ValueError(f"{path}: F is all zeros")
    return F


def _estimated_fundamental(live: np.ndarray, key: np.ndarray):
    from ..geometry import estimate_fundamental

    est = estimate_fundamental(key, live)  # image 0 = keyframe, image 1 = live
    return (est.F, "estimated") if est.ok else (None, f"none ({est.reason})")


def _check_paths(args: argparse.Namespace) -> None:
    """Fail on missing inputs and unwritable outputs before the slow imports (torch)."""
    from pathlib import Path

    if not args.weights:
        from .shipped import default_weights_path

        args.weights = str(default_weights_path())
    weights = Path(args.weights)
    if not weights.is_file():
        raise FileNotFoundError(f"weights file not found: {weights}")
    config = Path(args.config) if args.config else (weights.with_suffix(".yaml") if weights else None)
    if config is not None and not config.is_file():
        raise FileNotFoundError(f"model config not found: {config}"
                                + ("" if args.config else " (expected beside the weights; or pass --config)"))
    import cv2

    for flag, out in (("--live-mask", args.live_mask), ("--keyframe-mask", args.keyframe_mask),
                      ("--debug", getattr(args, "debug", None))):
        if out and not Path(out).resolve().parent.is_dir():
            raise ValueError(f"{flag} {out}: folder {Path(out).resolve().parent} does not exist")
        if out and not cv2.haveImageWriter(out):
            raise ValueError(f"{flag} {out}: OpenCV cannot write this file type (use .png)")


def _detect_changes(args: argparse.Namespace) -> int:
    import cv2

    from ..imageio import read_image

    _check_paths(args)
    F_file = _read_fundamental(args.fundamental) if args.fundamental else None
    live, key = read_image(args.live), read_image(args.keyframe)
    from .shipped import domain_note
    from .weights import load  # imports torch: after the cheap checks

    model = load(args.weights, args.config)
    note = domain_note(model.cfg)
    if note:
        print(f"note: {note}", file=sys.stderr)
    F, source = (F_file, "file") if F_file is not None else _estimated_fundamental(live, key)
    r = model.infer(live, key, F)
    num = lambda x: None if x is None or (isinstance(x, float) and math.isnan(x)) else x  # noqa: E731
    box = lambda b: None if b is None else [round(float(v), 1) for v in b]  # noqa: E731
    out = {"F_source": source, "method": r.method, "model_trained_on": model.cfg.training_data or None, "live_objects": len(r.live), "keyframe_objects": len(r.keyframe),
           "changes": [{"status": c.status.name, "live_index": c.live_index, "keyframe_index": c.keyframe_index,
                        "live_box": box(c.live_box), "keyframe_box": box(c.keyframe_box),
                        "live_class": c.live_class, "keyframe_class": c.keyframe_class,
                        "confidence": round(c.confidence, 4), "distance": num(c.distance),
                        "change_score": num(c.change_score)} for c in r.changes]}
    for path, mask in ((args.live_mask, r.live_mask), (args.keyframe_mask, r.keyframe_mask)):
        if path and not cv2.imwrite(path, mask):
            raise ValueError(f"cannot write mask {path!r}")
    if getattr(args, "debug", None):
        _write_debug(args.debug, r, live, key, source)
    print(json.dumps(out, indent=2))
    return 0


def _write_debug(path: str, result, live: np.ndarray, key: np.ndarray, f_source: str) -> None:
    """The node's debug view of one result, written as an image file (PNG: lossless)."""
    from pathlib import Path

    from ..pipeline.debug import encode_debug, render_debug_bgr

    ext = Path(path).suffix.lower() or ".png"
    data = encode_debug(render_debug_bgr(result, live, key, f_source.split(" ")[0]), ext)
    try:
        Path(path).write_bytes(data)
    except OSError as exc:
        raise ValueError(f"cannot write --debug {path}: {exc.strerror or exc}") from None
