"""Two trivial matchers on ground-truth boxes, used to gauge benchmark difficulty.

Both score all box pairs and assign each object its nearest still-free partner,
lowest cost first (greedy one-to-one nearest neighbour); without a cost limit
every object of the smaller view gets a partner, so objects seen in one view
only are matched wrongly, as with the paper's NN baseline.
"""
from __future__ import annotations

import cv2
import numpy as np


def greedy_nearest(cost: np.ndarray, max_cost: float = np.inf) -> np.ndarray:
    """(M, 2) one-to-one pairs taken by ascending cost while cost < ``max_cost``."""
    n, m = cost.shape
    out: list[tuple[int, int]] = []
    used0, used1 = np.zeros(n, bool), np.zeros(m, bool)
    for k in np.argsort(cost, axis=None, kind="stable"):
        i, j = divmod(int(k), m)
        if not cost[i, j] < max_cost or len(out) == min(n, m):
            break
        if not (used0[i] or used1[j]):
            used0[i] = used1[j] = True
            out.append((i, j))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def centre_cost(boxes0: np.ndarray, boxes1: np.ndarray) -> np.ndarray:
    """Centre distance normalised by the mean box size sqrt(w h) of the two boxes."""
    c0 = (boxes0[:, :2] + boxes0[:, 2:]) / 2
    c1 = (boxes1[:, :2] + boxes1[:, 2:]) / 2
    s0 = np.sqrt(np.prod(boxes0[:, 2:] - boxes0[:, :2], axis=1))
    s1 = np.sqrt(np.prod(boxes1[:, 2:] - boxes1[:, :2], axis=1))
    d = np.linalg.norm(c0[:, None] - c1[None], axis=2)
    return d / (0.5 * (s0[:, None] + s1[None]) + 1e-6)


def match_nearest_centre(boxes0: np.ndarray, boxes1: np.ndarray, max_cost: float = np.inf) -> np.ndarray:
    """Nearest box centres (in mean box sizes), greedy one-to-one."""
    return greedy_nearest(centre_cost(boxes0, boxes1), max_cost)


def colour_histograms(image: np.ndarray, boxes: np.ndarray, bins: int = 12) -> list[np.ndarray]:
    """Normalised rg-chromaticity histograms (bins x bins) of the box crops.

    The image is gray-world white balanced first; chromaticity r = R / (R+G+B),
    g = G / (R+G+B) ignores brightness, so shading and exposure changes between
    epochs matter less than with raw colour histograms.
    """
    f = image.astype(np.float32)
    f *= 128.0 / np.maximum(f.reshape(-1, 3).mean(axis=0), 1.0)
    s = f.sum(axis=2) + 1.0
    rg = np.stack([f[..., 2] / s, f[..., 1] / s], axis=2).astype(np.float32)
    out = []
    for x1, y1, x2, y2 in np.round(boxes).astype(int):
        crop = rg[max(y1, 0):max(y2, y1 + 1), max(x1, 0):max(x2, x1 + 1)]
        h = cv2.calcHist([crop], [0, 1], None, [bins, bins], [0, 1, 0, 1]).astype(np.float32)
        out.append(h / max(float(h.sum()), 1.0))
    return out


def histogram_cost(image0, boxes0, image1, boxes1) -> np.ndarray:
    """Bhattacharyya distance between the box colour histograms (0 = identical).

    Equals OpenCV's HISTCMP_BHATTACHARYYA, sqrt(1 - sum sqrt(a b)), for the
    normalised histograms, computed for all pairs at once.
    """
    h0, h1 = colour_histograms(image0, boxes0), colour_histograms(image1, boxes1)
    if not h0 or not h1:
        return np.ones((len(h0), len(h1)))
    a = np.sqrt(np.stack(h0).reshape(len(h0), -1).astype(np.float64))
    b = np.sqrt(np.stack(h1).reshape(len(h1), -1).astype(np.float64))
    return np.sqrt(np.clip(1.0 - a @ b.T, 0.0, 1.0))


def match_colour_histogram(image0, boxes0, image1, boxes1, max_cost: float = np.inf) -> np.ndarray:
    """Nearest colour histograms (Bhattacharyya distance), greedy one-to-one."""
    return greedy_nearest(histogram_cost(image0, boxes0, image1, boxes1), max_cost)


def thumbnail_descriptors(image: np.ndarray, boxes: np.ndarray, size: int = 16) -> np.ndarray:
    """(N, size*size*3) unit descriptors: the gray-world balanced box crop resized to
    ``size`` x ``size`` (area averaging), mean-centred and L2-normalised."""
    f = image.astype(np.float32)
    f *= 128.0 / np.maximum(f.reshape(-1, 3).mean(axis=0), 1.0)
    H, W = image.shape[:2]
    out = np.zeros((len(boxes), size * size * 3), np.float32)
    for k, (x1, y1, x2, y2) in enumerate(np.round(boxes).astype(int)):
        x1, y1 = min(max(x1, 0), W - 1), min(max(y1, 0), H - 1)
        crop = f[y1:max(min(y2, H), y1 + 1), x1:max(min(x2, W), x1 + 1)]
        t = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA).ravel()
        t -= t.mean()
        out[k] = t / (np.linalg.norm(t) + 1e-6)
    return out


def appearance_cost(image0, boxes0, image1, boxes1) -> np.ndarray:
    """Appearance distance in [0, 1] of the NN / ENN baselines: (1 - NCC) / 2 of the
    16 x 16 colour thumbnails of the box crops (0 = identical up to brightness)."""
    if len(boxes0) == 0 or len(boxes1) == 0:
        return np.ones((len(boxes0), len(boxes1)))
    d0, d1 = thumbnail_descriptors(image0, boxes0), thumbnail_descriptors(image1, boxes1)
    return np.clip((1.0 - d0.astype(np.float64) @ d1.T.astype(np.float64)) / 2.0, 0.0, 1.0)


def category_gate(labels0: np.ndarray, labels1: np.ndarray) -> np.ndarray:
    """(n, m) bool: same category."""
    return np.asarray(labels0)[:, None] == np.asarray(labels1)[None, :]


def match_gated_nn(appearance: np.ndarray, labels0, labels1) -> np.ndarray:
    """Category-gated nearest neighbour on an appearance distance (the paper's NN, no threshold)."""
    cost = np.where(category_gate(labels0, labels1), appearance, np.inf)
    return greedy_nearest(cost)


def enn_cost(appearance: np.ndarray, F, boxes0, boxes1, mu: float = 2.0) -> np.ndarray:
    """The paper's ENN: appearance similarity 1 - d^2 (d an appearance distance in [0, 1])
    times the epipolar weight exp(-D^2 / 2 mu^2); returned as a cost (negated score)."""
    from ..geometry import epipolar_weight, normalized_epipolar_distance

    sim = 1.0 - np.asarray(appearance) ** 2
    if F is None or len(boxes0) == 0 or len(boxes1) == 0:
        return -sim
    w = epipolar_weight(normalized_epipolar_distance(F, boxes0, boxes1), mu)
    return -(sim * w)


def match_gated_enn(appearance: np.ndarray, F, boxes0, boxes1, labels0, labels1, mu: float = 2.0) -> np.ndarray:
    """Category-gated ENN (appearance x epipolar weight), greedy one-to-one, no threshold."""
    cost = np.where(category_gate(labels0, labels1), enn_cost(appearance, F, boxes0, boxes1, mu), np.inf)
    return greedy_nearest(cost)


def no_reject_ceiling(labels0, labels1, matches: np.ndarray) -> tuple[int, int]:
    """(correct, total) pairs of the best category-gated matcher that never rejects.

    Such a matcher pairs min(n_c, m_c) objects of every category c. The best one
    keeps every true same-category match, spends its forced extra pairs on objects
    whose true partner has another category (wrong anyway), and leaves truly
    unmatched objects single where it can.
    """
    labels0, labels1 = np.asarray(labels0), np.asarray(labels1)
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    p0, p1 = np.full(len(labels0), -1), np.full(len(labels1), -1)
    p0[matches[:, 0]], p1[matches[:, 1]] = matches[:, 1], matches[:, 0]
    correct = total = 0
    for c in set(labels0.tolist()) | set(labels1.tolist()):
        i0, i1 = np.flatnonzero(labels0 == c), np.flatnonzero(labels1 == c)
        same = int(np.sum([p0[i] >= 0 and labels1[p0[i]] == c for i in i0]))
        x0 = int(np.sum([p0[i] >= 0 and labels1[p0[i]] != c for i in i0]))
        x1 = int(np.sum([p1[j] >= 0 and labels0[p1[j]] != c for j in i1]))
        u0, u1 = len(i0) - same - x0, len(i1) - same - x1
        k = min(len(i0), len(i1))
        extra = k - same
        correct += same + u0 - max(0, extra - x0) + u1 - max(0, extra - x1)
        total += len(i0) + len(i1) - k
    return correct, total


def ambiguity(appearance: np.ndarray, labels0, labels1, matches: np.ndarray) -> tuple[int, int]:
    """(wrong, total): true same-category matches (counted from both views) whose nearest
    same-category appearance candidate in the other view is not the partner."""
    gate = category_gate(labels0, labels1)
    cost = np.where(gate, appearance, np.inf)
    wrong = total = 0
    for i, j in np.asarray(matches, dtype=np.int64).reshape(-1, 2):
        if not gate[i, j]:
            continue
        total += 2
        wrong += int(np.argmin(cost[i]) != j) + int(np.argmin(cost[:, j]) != i)
    return wrong, total
