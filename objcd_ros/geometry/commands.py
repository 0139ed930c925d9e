"""``objcd fundamental``: estimate F between two image files."""
from __future__ import annotations

import argparse
import json
import math

from .estimate import ESTIMATORS, estimate_fundamental
from .features import FEATURE_KINDS

MIN_FEATURES = 8  # F needs eight correspondences
MAX_FEATURES = 100_000  # matching memory is bounded, but time grows with the square


def register(sub: argparse._SubParsersAction) -> None:
    """Add the geometry subcommands."""
    p = sub.add_parser("fundamental", help="estimate the fundamental matrix between two images",
                       description="Estimate F with x1^T F x0 = 0 between IMAGE0 and IMAGE1 "
                                   "and print it as JSON.")
    p.add_argument("image0", help="first image (the keyframe, keyframe first as in every objcd command)")
    p.add_argument("image1", help="second image (the live frame)")
    p.add_argument("--feature", choices=FEATURE_KINDS, default="rootsift", help="local features (default rootsift)")
    p.add_argument("--estimator", choices=ESTIMATORS, default="poselib", help="robust estimator (default poselib)")
    p.add_argument("--threshold", type=float, default=1.0, help="inlier epipolar error, px (> 0)")
    p.add_argument("--max-features", type=int, default=2000,
                   help=f"features per image, {MIN_FEATURES}..{MAX_FEATURES} (default 2000)")
    p.set_defaults(func=_fundamental)


def _check_args(args: argparse.Namespace) -> None:
    if not (math.isfinite(args.threshold) and args.threshold > 0):
        raise ValueError(f"--threshold must be a positive number of pixels, got {args.threshold:g}")
    if not MIN_FEATURES <= args.max_features <= MAX_FEATURES:
        raise ValueError(f"--max-features must be in {MIN_FEATURES}..{MAX_FEATURES}, got {args.max_features}")


def _fundamental(args: argparse.Namespace) -> int:
    import cv2

    from ..imageio import read_image

    _check_args(args)
    res = estimate_fundamental(read_image(args.image0, cv2.IMREAD_UNCHANGED),
                               read_image(args.image1, cv2.IMREAD_UNCHANGED), feature=args.feature,
                               estimator=args.estimator, threshold=args.threshold,
                               max_features=args.max_features)
    out = {"ok": res.ok, "reason": res.reason, "num_matches": res.num_matches,
           "num_inliers": res.num_inliers, "inlier_ratio": round(res.inlier_ratio, 4),
           "F": res.F.tolist() if res.F is not None else None}
    print(json.dumps(out, indent=2))
    return 0 if res.ok else 1
