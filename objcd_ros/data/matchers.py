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
    """Bhattacharyya distance between the box colour histograms (0 = identical)."""
    h0, h1 = colour_histograms(image0, boxes0), colour_histograms(image1, boxes1)
    cost = np.ones((len(h0), len(h1)))
    for i, a in enumerate(h0):
        for j, b in enumerate(h1):
            cost[i, j] = cv2.compareHist(a, b, cv2.HISTCMP_BHATTACHARYYA)
    return cost


def match_colour_histogram(image0, boxes0, image1, boxes1, max_cost: float = np.inf) -> np.ndarray:
    """Nearest colour histograms (Bhattacharyya distance), greedy one-to-one."""
    return greedy_nearest(histogram_cost(image0, boxes0, image1, boxes1), max_cost)
