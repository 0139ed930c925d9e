"""ROS messages -> pipeline ``Frame`` (duck-typed; no rclpy import).

Works on rclpy message objects and on rosbags-deserialized ones alike (same attribute
names; ``data`` may be bytes, ``array.array`` or a numpy array). Every problem raises
``InputError`` whose ``reason`` is a ``SkipReason`` and whose message is one clear line.

- ``stamp_ns(header)``; ``image_to_bgr(msg)`` for sensor_msgs/Image (rgb8, bgr8,
  mono8, rgba8, bgra8; a zero-copy view of the buffer where the layout allows);
  ``compressed_to_bgr(msg)`` for sensor_msgs/CompressedImage (JPEG / PNG);
  ``any_image_to_bgr(msg)`` picks one by the ``format`` attribute;
  ``camera_info_to_K(msg, image_size)``; ``pose_to_matrix(msg)`` (PoseStamped or
  Pose -> 4x4 ``T_map_cam``); ``detections_from_msg(msg)`` (Detection2DArray ->
  ``ExternalDetections``); ``frame_from_msgs(image, camera_info, pose, detections)``.

The other direction (results -> messages) is ``objcd_ros.ros.convert``.
"""
from __future__ import annotations

import math
from typing import Any, List, Optional, Tuple

import numpy as np

from .frame import ExternalDetections, Frame
from .skip import InputError, SkipReason

ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}
MAX_SIDE = 16384  # pixels per side
MAX_PIXELS = 64 * 1024 * 1024


def stamp_ns(header: Any) -> int:
    """Nanoseconds of a std_msgs/Header (or of a builtin_interfaces/Time)."""
    t = getattr(header, "stamp", header)
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _buffer(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else data.astype(np.uint8).reshape(-1)
    try:
        return np.frombuffer(memoryview(data), np.uint8)
    except TypeError:
        return np.asarray(list(data), np.uint8)


def _check_size(h: int, w: int, what: str) -> None:
    if h <= 0 or w <= 0:
        raise InputError(SkipReason.BAD_IMAGE, f"{what} has zero size ({w}x{h})")
    if h > MAX_SIDE or w > MAX_SIDE or h * w > MAX_PIXELS:
        raise InputError(SkipReason.BAD_IMAGE, f"{what} is too large ({w}x{h}; at most {MAX_SIDE} per side "
                                               f"and {MAX_PIXELS} pixels)")


def image_to_bgr(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> HxWx3 uint8 BGR (a view of the message buffer for bgr8 and
    bgra8, a channel-reversed view for rgb8 / rgba8, a copy for mono8)."""
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise InputError(SkipReason.BAD_IMAGE, f"unsupported image encoding {enc!r} (accepted: "
                                               f"{', '.join(ENCODINGS)})")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    _check_size(h, w, "image")
    c = ENCODINGS[enc]
    if step < w * c:
        raise InputError(SkipReason.BAD_IMAGE, f"image step {step} < width {w} x {c} bytes for {enc}")
    buf = _buffer(msg.data)
    if buf.size < h * step:
        raise InputError(SkipReason.BAD_IMAGE, f"image buffer truncated: {buf.size} bytes < height {h} x "
                                               f"step {step}")
    rows = buf[:h * step].reshape(h, step)[:, :w * c].reshape(h, w, c)
    if enc == "bgr8":
        return rows
    if enc == "rgb8":
        return rows[:, :, ::-1]
    if enc == "bgra8":
        return rows[:, :, :3]
    if enc == "rgba8":
        return rows[:, :, 2::-1]
    return np.repeat(rows, 3, axis=2)  # mono8


def compressed_to_bgr(msg: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage (JPEG or PNG) -> HxWx3 uint8 BGR."""
    import cv2

    fmt = str(getattr(msg, "format", "")).lower()
    if not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise InputError(SkipReason.BAD_IMAGE, f"unsupported compressed format {fmt!r} (accepted: jpeg, png)")
    buf = _buffer(msg.data)
    if buf.size == 0:
        raise InputError(SkipReason.BAD_IMAGE, "compressed image has no data")
    from ..imageio import header_size

    size = header_size(buf[:65536].tobytes())
    if size is not None:  # refuse a huge claimed size before OpenCV allocates (or asserts on) it
        _check_size(int(size[1]), int(size[0]), f"compressed image ({fmt}) header")
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    except cv2.error as exc:
        detail = str(exc).strip().splitlines()[-1] if str(exc).strip() else "OpenCV error"
        raise InputError(SkipReason.BAD_IMAGE, f"compressed image ({fmt}, {buf.size} bytes) cannot be "
                                               f"decoded: {detail}") from None
    if img is None:
        raise InputError(SkipReason.BAD_IMAGE, f"compressed image ({fmt}, {buf.size} bytes) cannot be decoded")
    _check_size(img.shape[0], img.shape[1], "decoded image")
    return img


def any_image_to_bgr(msg: Any) -> np.ndarray:
    """Image or CompressedImage (told apart by the ``format`` attribute)."""
    return compressed_to_bgr(msg) if hasattr(msg, "format") and not hasattr(msg, "encoding") else image_to_bgr(msg)


def camera_info_to_K(msg: Any, image_size: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """sensor_msgs/CameraInfo -> 3x3 K; ``image_size`` (height, width) must agree with
    the info's height/width. Distortion is not applied (rectified images are assumed)."""
    K = np.asarray(list(msg.k), np.float64)
    if K.size != 9:
        raise InputError(SkipReason.BAD_CAMERA_INFO, f"camera_info K has {K.size} values, not 9")
    K = K.reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise InputError(SkipReason.BAD_CAMERA_INFO, "camera_info K contains NaN or Inf")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or abs(K[2, 2] - 1.0) > 1e-6 or np.any(K[2, :2] != 0):
        raise InputError(SkipReason.BAD_CAMERA_INFO, f"camera_info K is not a pinhole matrix (fx {K[0, 0]:g}, "
                                                     f"fy {K[1, 1]:g}, last row {K[2].tolist()})")
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise InputError(SkipReason.BAD_CAMERA_INFO, f"camera_info has zero size ({w}x{h})")
    if image_size is not None and (h, w) != tuple(image_size):
        raise InputError(SkipReason.CAMERA_INFO_MISMATCH, f"camera_info is {w}x{h} but the image is "
                                                          f"{image_size[1]}x{image_size[0]}")
    return K


def pose_to_matrix(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseStamped or Pose -> 4x4 T (rotation from the normalised quaternion)."""
    p = getattr(msg, "pose", msg)
    t = np.array([p.position.x, p.position.y, p.position.z], np.float64)
    q = np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w], np.float64)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise InputError(SkipReason.BAD_POSE, "pose contains NaN or Inf")
    n = float(np.linalg.norm(q))
    if n < 1e-6:
        raise InputError(SkipReason.BAD_POSE, "pose orientation is a zero quaternion")
    x, y, z, w = q / n
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = t
    return T


def detections_from_msg(msg: Any) -> ExternalDetections:
    """vision_msgs/Detection2DArray -> ExternalDetections (class and score of each
    detection's best hypothesis; a detection without results gets class "object", score 1)."""
    boxes, names, scores = [], [], []
    for d in msg.detections:
        cx, cy = float(d.bbox.center.position.x), float(d.bbox.center.position.y)
        sx, sy = float(d.bbox.size_x), float(d.bbox.size_y)
        if not all(math.isfinite(v) for v in (cx, cy, sx, sy)) or sx <= 0 or sy <= 0:
            raise InputError(SkipReason.BAD_DETECTIONS, f"detection box centre ({cx}, {cy}) size ({sx}, {sy}) "
                                                        "is not a finite, positive box")
        best = max(d.results, key=lambda r: float(r.hypothesis.score), default=None)
        name = "object" if best is None else str(best.hypothesis.class_id)
        score = 1.0 if best is None else float(best.hypothesis.score)
        if not math.isfinite(score):
            raise InputError(SkipReason.BAD_DETECTIONS, "detection score is NaN or Inf")
        boxes.append([cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2])
        names.append(name)
        scores.append(score)
    return ExternalDetections(np.asarray(boxes, np.float32).reshape(-1, 4), names, np.asarray(scores, np.float32))


def frame_from_msgs(image: Any, camera_info: Any = None, pose: Any = None, detections: Any = None) -> Frame:
    """One Frame from an Image or CompressedImage and its optional companions (stamp and
    frame_id from the image header)."""
    bgr = any_image_to_bgr(image)
    K = None if camera_info is None else camera_info_to_K(camera_info, bgr.shape[:2])
    T = None if pose is None else pose_to_matrix(pose)
    dets = None if detections is None else detections_from_msg(detections)
    return Frame(stamp_ns(image.header), str(image.header.frame_id), bgr, K, T, dets)


__all__: List[str] = [
    "ENCODINGS", "InputError", "SkipReason", "any_image_to_bgr", "camera_info_to_K", "compressed_to_bgr",
    "detections_from_msg", "frame_from_msgs", "image_to_bgr", "pose_to_matrix", "stamp_ns"]
