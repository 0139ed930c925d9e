"""Epipolar distances: per point, symmetric, and the paper's normalized box distance.

``normalized_epipolar_distance`` and ``epipolar_weight`` accept numpy arrays or
torch tensors (the same code runs on both); the rest is numpy.
"""
from __future__ import annotations

from typing import Any, Union

import numpy as np

MuSpec = Union[float, str]


def _ns(x: Any):
    """The array namespace of x: torch for tensors, numpy otherwise."""
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    return np


def _homogeneous(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.hstack([points, np.ones((len(points), 1))])


def symmetric_epipolar_distance(F: np.ndarray, pts0: np.ndarray, pts1: np.ndarray) -> np.ndarray:
    """Per correspondence: mean of the point-to-line distances in both images (pixels).

    F follows ``x1^T F x0 = 0``. Lines with a zero normal (F == 0) give distance 0.
    """
    x0, x1 = _homogeneous(pts0), _homogeneous(pts1)
    if len(x0) != len(x1):
        raise ValueError(f"pts0 and pts1 differ in length: {len(x0)} != {len(x1)}")
    F = np.asarray(F, dtype=np.float64)
    l1 = x0 @ F.T  # lines in image 1
    l0 = x1 @ F  # lines in image 0
    r = np.abs(np.sum(x1 * l1, axis=1))
    n1 = np.linalg.norm(l1[:, :2], axis=1)
    n0 = np.linalg.norm(l0[:, :2], axis=1)
    d1 = np.divide(r, n1, out=np.zeros_like(r), where=n1 > 0)
    d0 = np.divide(r, n0, out=np.zeros_like(r), where=n0 > 0)
    return 0.5 * (d0 + d1)


def box_centers_sizes(boxes: Any, min_size: float = 1.0):
    """Centres (N,2) and sizes (N,2) of boxes given as (x1, y1, x2, y2) rows."""
    xp = _ns(boxes)
    c = (boxes[:, :2] + boxes[:, 2:4]) * 0.5
    wh = boxes[:, 2:4] - boxes[:, :2]
    wh = xp.clip(wh, min_size, None) if xp is np else wh.clamp(min=min_size)
    return c, wh


def normalized_epipolar_distance(F: Any, boxes0: Any, boxes1: Any) -> Any:
    """The paper's normalized epipolar distance matrix D (eq. epi_dist), shape (n, m).

    ``boxes0`` (n, 4) are boxes of graph G1 in image 0, ``boxes1`` (m, 4) boxes of
    G2 in image 1, as (x1, y1, x2, y2) pixels; F follows ``x1^T F x0 = 0``.
    For node i in image 0 and node j in image 1: ``l_j = F^T p_j`` is the epipolar
    line of j's box centre in image 0, ``v_ij`` the perpendicular vector from p_i
    to l_j, and ``D_ij = sqrt(v_x^2 / w_j^2 + v_y^2 / h_j^2)`` with the width and
    height of node j's box (as in the paper). Zero lines (F == 0) give D = 0.
    """
    xp = _ns(boxes0)
    if xp is np:
        boxes0 = np.asarray(boxes0, dtype=np.float64).reshape(-1, 4)
        boxes1 = np.asarray(boxes1, dtype=np.float64).reshape(-1, 4)
        F = np.asarray(F, dtype=np.float64)
        ones0, ones1 = np.ones((len(boxes0), 1)), np.ones((len(boxes1), 1))
        cat = np.concatenate
    else:
        F = xp.as_tensor(F, dtype=boxes0.dtype, device=boxes0.device)
        boxes1 = xp.as_tensor(boxes1, dtype=boxes0.dtype, device=boxes0.device)
        ones0 = boxes0.new_ones((boxes0.shape[0], 1))
        ones1 = boxes1.new_ones((boxes1.shape[0], 1))
        cat = xp.cat
    c0, _ = box_centers_sizes(boxes0)
    c1, wh1 = box_centers_sizes(boxes1)
    p0 = cat([c0, ones0], 1)  # (n, 3)
    p1 = cat([c1, ones1], 1)  # (m, 3)
    lines = p1 @ F  # (m, 3): rows are F^T p_j, lines in image 0
    ab = lines[:, :2]
    norm2 = (ab**2).sum(1)  # (m,)
    residual = p0 @ lines.T  # (n, m): p_i . l_j
    # v_ij = residual / |ab|^2 * ab ; D = |residual| / |ab|^2 * sqrt(a^2/w^2 + b^2/h^2)
    scale = (((ab / wh1) ** 2).sum(1)) ** 0.5  # (m,)
    safe = xp.where(norm2 > 0, norm2, norm2 * 0 + 1)
    D = abs(residual) * (scale / safe)[None, :]
    return xp.where((norm2 > 0)[None, :], D, D * 0)


def epipolar_weight(D: Any, mu: MuSpec = 2.0) -> Any:
    """Epipolar weight ``exp(-D^2 / (2 mu^2))`` of the paper (eq. epipolar_similarity).

    ``mu`` is a positive float (the paper's section 5.1 sets mu_D = 2) or ``"std"``
    (the standard deviation of D, as section 3.4 words it). With "std" and a D whose
    spread is zero (one pair, or all equal), the weight is 1 everywhere.
    """
    xp = _ns(D)
    if isinstance(mu, str):
        if mu != "std":
            raise ValueError(f"mu must be a positive number or 'std', got {mu!r}")
        if xp is np:
            sigma = float(np.std(D)) if np.size(D) > 1 else 0.0
        else:
            sigma = float(D.std(unbiased=False)) if D.numel() > 1 else 0.0
        if not sigma > 0:
            return D * 0 + 1
    else:
        sigma = float(mu)
        if not sigma > 0:
            raise ValueError(f"mu must be positive, got {mu}")
    return xp.exp(-(D**2) / (2.0 * sigma * sigma))
