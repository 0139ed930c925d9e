"""Multi-view geometry of the object map: projection, box-centre triangulation, parallax.

Poses are ``T_map_cam`` (4x4) of ROS optical frames (x right, y down, z forward);
K is a 3x3 pinhole matrix; boxes are xyxy pixels. A landmark's position is the
point whose projection is the centre of its boxes (linear DLT over all views,
each row scaled by the box size so that big, near boxes do not dominate).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np


def centre(box: np.ndarray) -> np.ndarray:
    """(..., 2) centres of (..., 4) xyxy boxes."""
    b = np.asarray(box, np.float64)
    return np.stack([(b[..., 0] + b[..., 2]) * 0.5, (b[..., 1] + b[..., 3]) * 0.5], -1)


def box_size(box: np.ndarray) -> np.ndarray:
    """(...,) geometric-mean side sqrt(w * h) of xyxy boxes, at least 1 px: the unit of "box sizes"."""
    b = np.asarray(box, np.float64)
    w = np.maximum(b[..., 2] - b[..., 0], 1.0)
    h = np.maximum(b[..., 3] - b[..., 1], 1.0)
    return np.sqrt(w * h)


def to_camera(X: np.ndarray, T_map_cam: np.ndarray) -> np.ndarray:
    """(N, 3) map points in the camera frame."""
    R, t = T_map_cam[:3, :3], T_map_cam[:3, 3]
    return (np.asarray(X, np.float64).reshape(-1, 3) - t) @ R


def project(X: np.ndarray, K: np.ndarray, T_map_cam: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """((N, 2) pixels, (N,) depth z) of map points; pixels are NaN-free (z clamped at 1 mm)."""
    Xc = to_camera(X, T_map_cam)
    z = Xc[:, 2]
    zc = np.where(np.abs(z) < 1e-3, 1e-3, z)
    uv = (Xc[:, :2] / zc[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def projection_matrix(K: np.ndarray, T_map_cam: np.ndarray) -> np.ndarray:
    """3x4 P = K [R^T | -R^T t] mapping homogeneous map points to pixels."""
    R, t = T_map_cam[:3, :3], T_map_cam[:3, 3]
    return K @ np.hstack([R.T, (-R.T @ t)[:, None]])


def triangulate(uv: np.ndarray, Ps: Sequence[np.ndarray], weights: Optional[np.ndarray] = None
                ) -> Optional[np.ndarray]:
    """Linear (DLT) triangulation of one point from >= 2 views; None when degenerate."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if len(uv) < 2:
        return None
    w = np.ones(len(uv)) if weights is None else np.asarray(weights, np.float64)
    P = np.asarray(Ps, np.float64)  # (n, 3, 4)
    A = np.concatenate([uv[:, :1] * P[:, 2] - P[:, 0], uv[:, 1:] * P[:, 2] - P[:, 1]], 0)  # (2n, 4)
    A *= (np.concatenate([w, w]) / np.maximum(np.linalg.norm(A[:, :3], axis=1), 1e-12))[:, None]
    try:
        _, _, vt = np.linalg.svd(A)
    except np.linalg.LinAlgError:
        return None
    Xh = vt[-1]
    if abs(Xh[3]) < 1e-12 or not np.all(np.isfinite(Xh)):
        return None
    return Xh[:3] / Xh[3]


def ray_directions(uv: np.ndarray, K: np.ndarray, T_map_cam: np.ndarray) -> np.ndarray:
    """(N, 3) unit viewing rays (map frame) through pixels."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    d = np.linalg.solve(K, np.concatenate([uv, np.ones((len(uv), 1))], 1).T).T @ T_map_cam[:3, :3].T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def parallax_deg(X: np.ndarray, centres: np.ndarray) -> float:
    """Largest angle (degrees) between the rays from camera centres (N, 3) to the point X."""
    r = np.asarray(centres, np.float64).reshape(-1, 3) - np.asarray(X, np.float64)
    r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
    if len(r) < 2:
        return 0.0
    c = np.clip(r @ r.T, -1.0, 1.0)
    return math.degrees(math.acos(float(c.min())))


def metric_size(box: np.ndarray, depth: float, K: np.ndarray) -> np.ndarray:
    """(2,) width, height in metres of a box at a depth (a front-facing planar extent)."""
    b = np.asarray(box, np.float64)
    return np.array([(b[2] - b[0]) * depth / K[0, 0], (b[3] - b[1]) * depth / K[1, 1]])


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of xyxy boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda z: np.clip(z[:, 2] - z[:, 0], 0, None) * np.clip(z[:, 3] - z[:, 1], 0, None)  # noqa: E731
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def touches_border(box: np.ndarray, size: Tuple[int, int], margin: float = 2.0) -> bool:
    """The box is cut by the image border (its centre is then not the object's)."""
    h, w = size
    x0, y0, x1, y1 = (float(v) for v in box)
    return x0 <= margin or y0 <= margin or x1 >= w - margin or y1 >= h - margin


def position_sigma(X: np.ndarray, Ks: Sequence[np.ndarray], Ts: Sequence[np.ndarray], sigma_px: float) -> float:
    """1-sigma position uncertainty (m, largest axis) of a triangulated point: the inverse of the
    Gauss-Newton information of its projections, each pixel with ``sigma_px`` noise."""
    info = np.zeros((3, 3))
    for K, T in zip(Ks, Ts):
        R = T[:3, :3]
        Xc = to_camera(X, T)[0]
        z = max(float(Xc[2]), 1e-3)
        Jp = np.array([[K[0, 0] / z, 0.0, -K[0, 0] * Xc[0] / z**2], [0.0, K[1, 1] / z, -K[1, 1] * Xc[1] / z**2]])
        J = Jp @ R.T
        info += J.T @ J
    info /= max(sigma_px, 1e-6) ** 2
    try:
        cov = np.linalg.inv(info + np.eye(3) * 1e-9)
    except np.linalg.LinAlgError:
        return float("inf")
    ev = np.linalg.eigvalsh(cov)
    return float(math.sqrt(max(float(ev.max()), 0.0)))


_CORNERS = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])


def box_sides(X: np.ndarray, S: np.ndarray, K: np.ndarray, T_map_cam: np.ndarray) -> Tuple[np.ndarray, float]:
    """(xyxy image box of the axis-aligned 3D box centred at X with size S, its nearest corner depth)."""
    p, z = project(np.asarray(X, np.float64) + _CORNERS * np.asarray(S, np.float64), K, T_map_cam)
    return np.concatenate([p.min(0), p.max(0)]), float(z.min())


def fit_box(boxes: np.ndarray, Ks: Sequence[np.ndarray], Ts: Sequence[np.ndarray], sizes: Sequence[Tuple[int, int]],
            X0: np.ndarray, S0: np.ndarray, near_m: float = 0.5, margin: float = 2.0
            ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(centre, size) of the map-frame axis-aligned 3D box whose images best bound the boxes of >= 2 views
    (each side's error in box sizes, robust; a side on the image border says nothing and is left out),
    from X0, S0; None when it fails or puts a corner closer than ``near_m`` to a camera. The centre of
    an object with depth (a car seen obliquely) does not project to its box centres: this is its 3D centre."""
    from scipy.optimize import least_squares

    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(boxes) < 2:
        return None
    scale = box_size(boxes)
    keep = np.array([[b[0] > margin, b[1] > margin, b[2] < w - margin, b[3] < h - margin]
                     for b, (h, w) in zip(boxes, sizes)], bool)
    if keep.sum() < 6:
        return None

    def res(q: np.ndarray) -> np.ndarray:
        X, S = q[:3], np.exp(q[3:])
        r = [(box_sides(X, S, K, T)[0] - b) / s for b, s, K, T in zip(boxes, scale, Ks, Ts)]
        return np.asarray(r)[keep]

    q0 = np.concatenate([np.asarray(X0, np.float64), np.log(np.maximum(np.asarray(S0, np.float64), 0.05))])
    try:
        sol = least_squares(res, q0, loss="soft_l1", f_scale=0.1, max_nfev=200)
    except (ValueError, np.linalg.LinAlgError):
        return None
    X, S = sol.x[:3], np.exp(sol.x[3:])
    if not (np.all(np.isfinite(sol.x)) and sol.success):
        return None
    if min(box_sides(X, S, K, T)[1] for K, T in zip(Ks, Ts)) < near_m:
        return None
    return X, S
