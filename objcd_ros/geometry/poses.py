"""Fundamental matrix from known camera poses and intrinsics."""
from __future__ import annotations

import numpy as np


def skew(t: np.ndarray) -> np.ndarray:
    """Cross-product matrix [t]_x, so that skew(t) @ v == np.cross(t, v)."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def _check_matrix(name: str, m: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} contains NaN or Inf")
    return m


def fundamental_from_poses(
    K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray, min_baseline: float = 1e-6
) -> np.ndarray:
    """Fundamental matrix F of camera 0 -> camera 1 from intrinsics and relative pose.

    Conventions (exactly):
      * ``T_0to1`` is a 4x4 rigid transform mapping a point's coordinates in the
        camera-0 frame to its coordinates in the camera-1 frame:
        ``X1 = R @ X0 + t`` with ``R = T_0to1[:3, :3]``, ``t = T_0to1[:3, 3]``.
        Camera frames are the optical frames of ROS (x right, y down, z forward).
      * ``K0``, ``K1`` are 3x3 pinhole intrinsics; pixel ``x = K @ X / Z``.
      * The result satisfies ``x1^T F x0 = 0`` for homogeneous pixel points
        ``x0 = (u0, v0, 1)`` in image 0 and ``x1 = (u1, v1, 1)`` in image 1 that
        see the same 3D point. ``F @ x0`` is the epipolar line of x0 in image 1
        and ``F.T @ x1`` the line of x1 in image 0.
      * F is scaled to unit Frobenius norm.

    With a baseline ``|t|`` below ``min_baseline`` (same centre, pure rotation)
    no epipolar constraint exists; the all-zero matrix is returned, which the
    epipolar distance functions treat as "no constraint" (distance 0).
    """
    K0 = _check_matrix("K0", K0, (3, 3))
    K1 = _check_matrix("K1", K1, (3, 3))
    T = _check_matrix("T_0to1", T_0to1, (4, 4))
    R, t = T[:3, :3], T[:3, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("T_0to1[:3, :3] is not a rotation matrix")
    if np.linalg.norm(t) < min_baseline:
        return np.zeros((3, 3))
    E = skew(t) @ R
    F = np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)
    return F / np.linalg.norm(F)


def relative_pose(T_world_cam0: np.ndarray, T_world_cam1: np.ndarray) -> np.ndarray:
    """T_0to1 from two camera poses given as camera-to-world transforms."""
    T0 = _check_matrix("T_world_cam0", T_world_cam0, (4, 4))
    T1 = _check_matrix("T_world_cam1", T_world_cam1, (4, 4))
    return np.linalg.inv(T1) @ T0
