"""Fundamental matrix estimated from two images: features, matching, robust fit.

Default: RootSIFT + PoseLib LO-RANSAC (see docs/geometry.md for the measurement
behind this choice). OpenCV's USAC_MAGSAC is selectable. Never raises on a valid
image: every failure is an ``FundamentalEstimate`` with ``ok=False`` and a reason.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import cv2
import numpy as np

from .features import Features, extract_features, match_features

ESTIMATORS = ("poselib", "magsac", "ransac8")


@dataclass
class FundamentalEstimate:
    """Result of ``estimate_fundamental``; F follows ``x1^T F x0 = 0``."""

    ok: bool
    F: Optional[np.ndarray]
    reason: str = ""
    num_matches: int = 0
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    inliers0: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    inliers1: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    features0: Optional[Features] = None
    features1: Optional[Features] = None


def _fail(reason: str, **kw) -> FundamentalEstimate:
    return FundamentalEstimate(ok=False, F=None, reason=reason, **kw)


def _fit(pts0: np.ndarray, pts1: np.ndarray, estimator: str, threshold: float, seed: int):
    """Robust F fit; returns (F or None, boolean inlier mask)."""
    if estimator == "poselib":
        import poselib

        # min_iterations 20 (PoseLib's default is 100): the adaptive stop at 0.9999
        # success probability still decides; same accuracy on our pairs, ~1.5x faster.
        opts = {"max_epipolar_error": threshold, "seed": seed, "max_iterations": 10000,
                "min_iterations": 20, "success_prob": 0.9999}
        F, info = poselib.estimate_fundamental(pts0.astype(np.float64), pts1.astype(np.float64), opts)
        mask = np.asarray(info.get("inliers", []), dtype=bool)
        if F is None or mask.size != len(pts0):
            return None, np.zeros(len(pts0), bool)
        return np.asarray(F, dtype=np.float64), mask
    method = {"magsac": cv2.USAC_MAGSAC, "ransac8": cv2.FM_RANSAC}[estimator]
    cv2.setRNGSeed(seed)
    F, mask = cv2.findFundamentalMat(pts0, pts1, method, threshold, 0.9999, 10000)
    if F is None or F.shape != (3, 3):
        return None, np.zeros(len(pts0), bool)
    return F.astype(np.float64), mask.ravel().astype(bool)


def estimate_fundamental(
    img0: Optional[np.ndarray],
    img1: Optional[np.ndarray],
    *,
    features0: Optional[Features] = None,
    features1: Optional[Features] = None,
    feature: str = "rootsift",
    estimator: str = "poselib",
    max_features: int = 2000,
    scale: float = 1.0,
    ratio: float = 0.8,
    threshold: float = 1.0,
    min_inliers: int = 15,
    min_inlier_ratio: float = 0.15,
    max_homography_share: float = 0.95,
    seed: int = 0,
) -> FundamentalEstimate:
    """Estimate F (``x1^T F x0 = 0``) between image 0 and image 1.

    Either image may be replaced by precomputed ``features0``/``features1`` (from
    ``extract_features``, same ``feature`` kind), so a keyframe's features are
    computed once; ``scale`` < 1 detects features on downscaled images (faster).
    ``threshold`` is the inlier epipolar error in pixels. The
    result fails (``ok=False``, ``reason`` set) when features, matches or inliers
    are too few, or when one homography explains at least ``max_homography_share``
    of the inliers (planar scene or no baseline: F is then not determined).
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; choose one of {ESTIMATORS}")
    if not 0 < scale <= 1:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    if not (math.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be a positive number of pixels, got {threshold}")
    if int(max_features) < 1:
        raise ValueError(f"max_features must be >= 1, got {max_features}")
    try:
        f0 = features0 if features0 is not None else _extract(img0, "img0", feature, max_features, scale)
        f1 = features1 if features1 is not None else _extract(img1, "img1", feature, max_features, scale)
    except ValueError as exc:
        return _fail(f"bad input image: {exc}")
    kw = {"features0": f0, "features1": f1}
    for name, f in (("image 0", f0), ("image 1", f1)):
        if len(f) < 8:
            return _fail(f"too few features in {name}: {len(f)} < 8", **kw)
    pts0, pts1 = match_features(f0, f1, ratio=ratio)
    n = len(pts0)
    kw["num_matches"] = n
    if n < max(8, min_inliers):
        return _fail(f"too few matches: {n} < {max(8, min_inliers)}", **kw)
    F, mask = _fit(pts0, pts1, estimator, threshold, seed)
    if F is None or not np.all(np.isfinite(F)):
        return _fail(f"{estimator} found no fundamental matrix", **kw)
    k = int(mask.sum())
    kw.update(num_inliers=k, inlier_ratio=k / n, inliers0=pts0[mask], inliers1=pts1[mask])
    if k < min_inliers:
        return _fail(f"too few inliers: {k} < {min_inliers}", **kw)
    if k / n < min_inlier_ratio:
        return _fail(f"inlier ratio {k / n:.2f} < {min_inlier_ratio}", **kw)
    share = _homography_share(pts0[mask], pts1[mask], threshold)
    if share >= max_homography_share:
        return _fail(
            f"degenerate geometry: one homography explains {share:.0%} of the inliers "
            "(planar scene or no baseline)", **kw)
    return FundamentalEstimate(ok=True, F=F / np.linalg.norm(F), **kw)


def _extract(img: Optional[np.ndarray], name: str, feature: str, max_features: int,
             scale: float) -> Features:
    if img is None:
        raise ValueError(f"{name} is None and no precomputed features were given")
    return extract_features(img, kind=feature, max_features=max_features, scale=scale)


def _homography_share(pts0: np.ndarray, pts1: np.ndarray, threshold: float) -> float:
    """Share of F-inliers that one RANSAC homography explains within 2*threshold px."""
    if len(pts0) < 4:
        return 1.0
    # A homography explaining >= 95 % of the points is found in a handful of RANSAC
    # draws, so a short run is enough to tell degenerate scenes from real 3D ones.
    H, mask = cv2.findHomography(pts0, pts1, cv2.RANSAC, 2.0 * threshold, maxIters=200,
                                 confidence=0.99)
    if H is None:
        return 0.0
    return float(mask.ravel().astype(bool).mean())
