"""Pinhole cameras, world/optical-frame poses and the paper's viewpoint sets.

World frame (like a ROS ``map``): x along the street, y to the left, z up.
Camera frames are ROS optical frames (x right, y down, z forward). Poses are
4x4 camera-to-world transforms ``T_world_cam``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

# Rotation taking optical-frame vectors to a body frame (x forward, y left, z up).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# |yaw| ranges [deg] of the paper's target-view sets (section 4.1); set 1 is identical.
SET_YAW_RANGES: dict[int, tuple[float, float]] = {2: (0.0, 10.0), 3: (10.0, 20.0), 4: (20.0, 30.0)}
SET_IDS: tuple[int, ...] = (1, 2, 3, 4)
MAX_SHIFT_M = 1.0  # |dx|, |dy| <= 1 m
MAX_ROLL_PITCH_DEG = 5.0


def intrinsics(width: int, height: int, hfov_deg: float = 90.0) -> np.ndarray:
    """Pinhole K with square pixels, principal point at the image centre."""
    f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def body_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-frame rotation R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def camera_pose(x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0,
                yaw: float = 0.0) -> np.ndarray:
    """T_world_cam of an optical camera at (x, y, z) with body roll/pitch/yaw (rad).

    Pitch is positive nose-down about the body y axis (left), as in REP-103.
    """
    T = np.eye(4)
    T[:3, :3] = body_rotation(roll, pitch, yaw) @ R_BODY_OPTICAL
    T[:3, 3] = (x, y, z)
    return T


@dataclass(frozen=True)
class PoseOffset:
    """Target-view offset from the reference view, in the reference body frame."""

    dx: float = 0.0
    dy: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: round(float(v), 6) for k, v in asdict(self).items()}

    def apply(self, T_world_cam: np.ndarray) -> np.ndarray:
        """The pose of the target camera given the reference camera pose."""
        R_wc = T_world_cam[:3, :3]
        R_wb = R_wc @ R_BODY_OPTICAL.T  # reference body orientation
        d = body_rotation(math.radians(self.roll_deg), math.radians(self.pitch_deg),
                          math.radians(self.yaw_deg))
        T = np.eye(4)
        T[:3, :3] = R_wb @ d @ R_BODY_OPTICAL
        T[:3, 3] = T_world_cam[:3, 3] + R_wb @ np.array([self.dx, self.dy, 0.0])
        return T


def sample_offset(set_id: int, rng: np.random.Generator) -> PoseOffset:
    """A target-view offset of the paper's set ``set_id`` (1..4)."""
    if set_id == 1:
        return PoseOffset()
    if set_id not in SET_YAW_RANGES:
        raise ValueError(f"viewpoint set must be one of {SET_IDS}, got {set_id}")
    lo, hi = SET_YAW_RANGES[set_id]
    dx, dy = rng.uniform(-MAX_SHIFT_M, MAX_SHIFT_M, size=2)
    roll, pitch = rng.uniform(-MAX_ROLL_PITCH_DEG, MAX_ROLL_PITCH_DEG, size=2)
    yaw = rng.uniform(lo, hi) * rng.choice((-1.0, 1.0))
    return PoseOffset(float(dx), float(dy), float(roll), float(pitch), float(yaw))


def parse_sets(text: str) -> tuple[int, ...]:
    """Parse ``"1,2,3,4"`` into a tuple of set ids, with a clear error."""
    try:
        sets = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ValueError(f"--sets must be comma-separated integers, got {text!r}") from None
    bad = [s for s in sets if s not in SET_IDS]
    if not sets or bad:
        raise ValueError(f"--sets must be a non-empty subset of 1,2,3,4, got {text!r}")
    return sets


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``"512x256"`` into (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must look like 512x256, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ValueError(f"--size {text!r} out of range (16..8192 per side)")
    return w, h
