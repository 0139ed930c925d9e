"""Two-view renders of textured 3D planes with exact geometry (tests, benchmarks).

A scene is a list of planar quads (4 corners in camera-0 coordinates, ROS optical
frame: x right, y down, z forward) with a random texture each. Views are rendered
with exact homographies and painter's order, so every pixel's geometry is known.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class PlanarScene:
    """Quads (Q, 4, 3) in camera-0 coordinates and one BGR texture per quad."""

    quads: np.ndarray
    textures: list[np.ndarray]


def random_texture(rng: np.random.Generator, size: int = 384) -> np.ndarray:
    """Blob noise plus random shapes: plenty of corners for SIFT/ORB."""
    base = rng.uniform(0, 255, (size // 8, size // 8, 3)).astype(np.uint8)
    tex = cv2.resize(base, (size, size), interpolation=cv2.INTER_CUBIC)
    for _ in range(60):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = (int(v) for v in rng.integers(0, size, 2))
        r = int(rng.integers(4, size // 10))
        if rng.random() < 0.5:
            cv2.rectangle(tex, (x, y), (x + r, y + r), colour, -1)
        else:
            cv2.circle(tex, (x, y), r // 2, colour, -1)
    return tex


def street_scene(rng: np.random.Generator, n_boxes: int = 6, planar: bool = False) -> PlanarScene:
    """A street-like scene: ground, two facades, a back wall and box fronts.

    With ``planar=True`` only the back wall exists (a degenerate scene for F).
    """
    quads = [[[-12, -9, 40], [12, -9, 40], [12, 1.5, 40], [-12, 1.5, 40]]]  # back wall
    if not planar:
        quads += [
            [[-6, 1.5, 3], [6, 1.5, 3], [6, 1.5, 40], [-6, 1.5, 40]],  # ground
            [[-6, -9, 3], [-6, -9, 40], [-6, 1.5, 40], [-6, 1.5, 3]],  # left facade
            [[6, -9, 40], [6, -9, 3], [6, 1.5, 3], [6, 1.5, 40]],  # right facade
        ]
        for _ in range(n_boxes):
            x, z = rng.uniform(-4, 4), rng.uniform(6, 20)
            w, h = rng.uniform(0.5, 2.0), rng.uniform(0.8, 3.0)
            quads.append([[x, 1.5 - h, z], [x + w, 1.5 - h, z], [x + w, 1.5, z], [x, 1.5, z]])
    textures = [random_texture(rng) for _ in quads]
    return PlanarScene(np.asarray(quads, dtype=np.float64), textures)


def project(K: np.ndarray, T_cam: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of camera-0 points X (N, 3) in a camera T_cam (X_c = T X)."""
    Xc = X @ T_cam[:3, :3].T + T_cam[:3, 3]
    uvw = Xc @ K.T
    return uvw[:, :2] / uvw[:, 2:3], Xc[:, 2]


def render(scene: PlanarScene, K: np.ndarray, T_cam: np.ndarray, size: tuple[int, int],
           background: int = 40) -> np.ndarray:
    """BGR uint8 image (H, W, 3) of the scene seen by camera T_cam (4x4, from camera 0)."""
    w, h = size
    img = np.full((h, w, 3), background, np.uint8)
    order = []
    for q, quad in enumerate(scene.quads):
        px, depth = project(K, T_cam, quad)
        if np.all(depth > 0.1):
            order.append((float(depth.mean()), q, px))
    for _, q, px in sorted(order, reverse=True):  # far to near
        tex = scene.textures[q]
        ts = tex.shape[0] - 1
        src = np.float32([[0, 0], [ts, 0], [ts, ts], [0, ts]])
        H = cv2.getPerspectiveTransform(src, px.astype(np.float32))
        warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full(tex.shape[:2], 255, np.uint8), H, (w, h),
                                   flags=cv2.INTER_NEAREST)
        img[mask > 0] = warped[mask > 0]
    return img


def sample_plane_points(scene: PlanarScene, rng: np.random.Generator, n: int) -> np.ndarray:
    """n random 3D points (camera-0 coordinates) spread over the scene's quads."""
    q = rng.integers(0, len(scene.quads), n)
    a, b = rng.random(n), rng.random(n)
    c = scene.quads[q]
    top = c[:, 0] + (c[:, 1] - c[:, 0]) * a[:, None]
    bottom = c[:, 3] + (c[:, 2] - c[:, 3]) * a[:, None]
    return top + (bottom - top) * b[:, None]


def pose(yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0,
         t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 T_0to1 from Euler angles (yaw about y, pitch about x, roll about z) and t."""
    ry, rp, rr = np.deg2rad([yaw_deg, pitch_deg, roll_deg])
    Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(rp), -np.sin(rp)], [0, np.sin(rp), np.cos(rp)]])
    Rz = np.array([[np.cos(rr), -np.sin(rr), 0], [np.sin(rr), np.cos(rr), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx @ Ry
    T[:3, 3] = t
    return T


def intrinsics(width: int, height: int, fov_deg: float = 70.0) -> np.ndarray:
    """Pinhole K with the given horizontal field of view and the centre at the image middle."""
    f = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
    return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])
