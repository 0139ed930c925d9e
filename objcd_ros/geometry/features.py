"""Local features for fundamental-matrix estimation: RootSIFT (default), SIFT, ORB."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

FEATURE_KINDS = ("rootsift", "sift", "orb")


@dataclass(frozen=True)
class Features:
    """Keypoints (N, 2) float32 pixel coordinates and their descriptors (N, D)."""

    kind: str
    keypoints: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]  # (width, height)

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 single-channel copy of a grey, BGR or BGRA image.

    Non-uint8 images (uint16, float) are min-max scaled to 0..255.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ValueError(f"image must be HxW, HxWx3 or HxWx4, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img)


_DETECTORS: dict[tuple[str, int], cv2.Feature2D] = {}


def _detector(kind: str, max_features: int) -> cv2.Feature2D:
    key = (kind, max_features)
    if key not in _DETECTORS:
        if kind in ("rootsift", "sift"):
            _DETECTORS[key] = cv2.SIFT_create(nfeatures=max_features)
        elif kind == "orb":
            _DETECTORS[key] = cv2.ORB_create(nfeatures=max_features, fastThreshold=10)
        else:
            raise ValueError(f"unknown feature kind {kind!r}; choose one of {FEATURE_KINDS}")
    return _DETECTORS[key]


def extract_features(image: np.ndarray, kind: str = "rootsift", max_features: int = 2000,
                     scale: float = 1.0) -> Features:
    """Detect keypoints and compute descriptors on a grey or colour image.

    RootSIFT is SIFT with L1-normalised, square-rooted descriptors (Arandjelovic &
    Zisserman 2012), matched with L2. An image without texture yields 0 features.
    ``scale`` < 1 detects on a downscaled copy (about 1/scale^2 faster; keypoints
    are returned in full-resolution pixels, a little less precise).
    """
    if not 0 < scale <= 1:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    if int(max_features) < 1:
        raise ValueError(f"max_features must be >= 1, got {max_features}")
    gray = to_gray(image)
    h, w = gray.shape
    det = _detector(kind, max_features)
    if scale < 1 and min(h, w) * scale >= 8:
        small = cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))),
                           interpolation=cv2.INTER_AREA)
        f = extract_features(small, kind, max_features)
        sx, sy = w / small.shape[1], h / small.shape[0]
        pts = (f.keypoints + 0.5) * np.float32([sx, sy]) - 0.5
        return Features(kind, pts.astype(np.float32), f.descriptors, (w, h))
    if min(h, w) < 8:
        kps, desc = [], None
    else:
        kps, desc = det.detectAndCompute(gray, None)
    dim, dtype = (32, np.uint8) if kind == "orb" else (128, np.float32)
    if desc is None or len(kps) == 0:
        return Features(kind, np.zeros((0, 2), np.float32), np.zeros((0, dim), dtype), (w, h))
    pts = np.array([kp.pt for kp in kps], dtype=np.float32)
    if kind == "rootsift":
        desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + 1e-7)
        desc = np.sqrt(desc).astype(np.float32)
    return Features(kind, pts, desc, (w, h))


MATCH_BLOCK_ELEMENTS = 1 << 22
"""Distance-matrix entries computed at once in float matching (16 MB of float32):
memory stays bounded however many features there are."""


def _nearest_two(f0: Features, f1: Features,
                 block_elements: int = MATCH_BLOCK_ELEMENTS) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For each descriptor of f0: best index in f1, best and second distance; and f1 -> f0 best.

    Float descriptors: BLAS distance products over blocks of f0's rows, at most
    ``block_elements`` entries each (the full N0 x N1 matrix would grow with the
    square of the feature count). ORB: OpenCV's popcount Hamming matcher, which
    beats unpacking bits into a matrix product.
    """
    if f0.kind == "orb":
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        knn = bf.knnMatch(f0.descriptors, f1.descriptors, k=2)
        best = np.array([p[0].trainIdx for p in knn])
        d1 = np.array([p[0].distance for p in knn], np.float32)
        d2 = np.array([p[1].distance if len(p) > 1 else np.inf for p in knn], np.float32)
        back = np.full(len(f1), -1)
        for m in bf.match(f1.descriptors, f0.descriptors):
            back[m.queryIdx] = m.trainIdx
        return best, d1, d2, back
    d0, d1_ = f0.descriptors.astype(np.float32), f1.descriptors.astype(np.float32)
    n0, n1 = len(d0), len(d1_)
    sq0, sq1 = (d0 * d0).sum(1), (d1_ * d1_).sum(1)
    best = np.empty(n0, np.int64)
    first = np.empty(n0, np.float32)
    second = np.empty(n0, np.float32)
    back = np.zeros(n1, np.int64)
    back_d = np.full(n1, np.inf, np.float32)
    step = max(1, block_elements // max(1, n1))
    for s in range(0, n0, step):
        e = min(n0, s + step)
        dist = sq0[s:e, None] + sq1[None, :] - 2.0 * (d0[s:e] @ d1_.T)
        np.maximum(dist, 0.0, out=dist)
        rows = np.arange(e - s)
        col_best = dist.argmin(0)
        col_d = dist[col_best, np.arange(n1)]
        better = col_d < back_d  # strict: the first (lowest) row index wins ties, as argmin does
        back[better] = col_best[better] + s
        back_d[better] = col_d[better]
        b = dist.argmin(1)
        best[s:e] = b
        first[s:e] = dist[rows, b]
        dist[rows, b] = np.inf
        second[s:e] = dist.min(1)
    return best, np.sqrt(first), np.sqrt(second), back


def match_features(f0: Features, f1: Features, ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours passing Lowe's ratio test; returns matched points (K,2) x2."""
    if f0.kind != f1.kind:
        raise ValueError(f"cannot match {f0.kind} features with {f1.kind} features")
    empty = np.zeros((0, 2), np.float32)
    if len(f0) < 2 or len(f1) < 2:
        return empty, empty
    best, d1, d2, back = _nearest_two(f0, f1)
    keep = (d1 < ratio * d2) & (back[best] == np.arange(len(best)))
    return f0.keypoints[keep], f1.keypoints[best[keep]]
