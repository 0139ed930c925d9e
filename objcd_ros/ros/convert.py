"""Pipeline results -> ROS messages, for rclpy (the node) or for a rosbags typestore
(offline replay, no rclpy) from one set of builders.

Every builder takes ``types``: ``RCLPY`` (default; the rclpy message packages, imported
when first used) or ``RosbagsTypes(typestore)`` (rosbags message dataclasses, serialized
with ``types.serialize``). Both get every field explicitly, so the CDR bytes agree.

``header_msg``, ``detections_msg`` (vision_msgs/Detection2DArray), ``changes_msg``
(objcd_msgs/ObjectChangeArray), ``mask_msg`` (mono8), ``rgb_image_msg`` /
``debug_image_msg`` (rgb8), ``debug_msgs`` (rgb8 and / or a JPEG CompressedImage),
``label_info_msg`` (vision_msgs/LabelInfo),
``skip_diagnostics_msg`` (diagnostic_msgs/DiagnosticArray of one skipped frame) and
``result_msgs(result, live_bgr, keyframe_bgr)`` -> dict topic -> message with every
message carrying the live image's header. The input side (messages -> ``Frame``, no
rclpy) is ``objcd_ros.pipeline.messages``.
"""
from __future__ import annotations

import functools
import math
from typing import Any, Dict, List, Optional, Sequence

import numpy as np


class RclpyTypes:
    """Message classes of the installed ROS 2 message packages (rclpy's)."""

    def __call__(self, msgtype: str, **fields: Any) -> Any:
        return self.cls(msgtype)(**fields)

    @staticmethod
    @functools.lru_cache(maxsize=None)
    def cls(msgtype: str) -> Any:
        from .rosio import msg_class

        return msg_class(msgtype)

    def const(self, msgtype: str, name: str) -> Any:
        return getattr(self.cls(msgtype), name)

    @staticmethod
    def u8(arr: np.ndarray) -> Any:
        return np.ascontiguousarray(arr, np.uint8).tobytes()

    @staticmethod
    def f64(values: Any) -> Any:
        return [float(v) for v in np.asarray(values, np.float64).reshape(-1)]

    @staticmethod
    def byte(value: Any) -> Any:
        return value if isinstance(value, bytes) else bytes([int(value)])


class RosbagsTypes:
    """Message dataclasses of a rosbags typestore (``objcd_ros.bags.typestore()``)."""

    def __init__(self, typestore: Any) -> None:
        self.ts = typestore

    def __call__(self, msgtype: str, **fields: Any) -> Any:
        return self.ts.types[msgtype](**fields)

    def const(self, msgtype: str, name: str) -> Any:
        return getattr(self.ts.types[msgtype], name)

    def serialize(self, msg: Any) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))

    @staticmethod
    def u8(arr: np.ndarray) -> Any:
        return np.ascontiguousarray(arr, np.uint8).reshape(-1)

    @staticmethod
    def f64(values: Any) -> Any:
        return np.asarray(values, np.float64).reshape(-1)

    @staticmethod
    def byte(value: Any) -> Any:
        return value[0] if isinstance(value, bytes) else int(value)


RCLPY = RclpyTypes()


def header_msg(stamp: int, frame_id: str, types: Any = RCLPY) -> Any:
    t = types("builtin_interfaces/msg/Time", sec=int(stamp // 1_000_000_000), nanosec=int(stamp % 1_000_000_000))
    return types("std_msgs/msg/Header", stamp=t, frame_id=str(frame_id))


def _bbox(types: Any, box: Any) -> Any:
    x0, y0, x1, y1 = (0.0, 0.0, 0.0, 0.0) if box is None else (float(v) for v in box)
    centre = types("vision_msgs/msg/Pose2D", position=types("vision_msgs/msg/Point2D", x=(x0 + x1) / 2,
                                                            y=(y0 + y1) / 2), theta=0.0)
    return types("vision_msgs/msg/BoundingBox2D", center=centre, size_x=x1 - x0, size_y=y1 - y0)


def _hypothesis(types: Any, name: Optional[str], score: Optional[float]) -> Any:
    pose = types("geometry_msgs/msg/Pose", position=types("geometry_msgs/msg/Point", x=0.0, y=0.0, z=0.0),
                 orientation=types("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0))
    return types("vision_msgs/msg/ObjectHypothesisWithPose",
                 hypothesis=types("vision_msgs/msg/ObjectHypothesis", class_id=str(name),
                                  score=float(score if score is not None else 1.0)),
                 pose=types("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=types.f64(np.zeros(36))))


def _detection(header: Any, box: Any, name: Optional[str], score: Optional[float], det_id: str = "",
               types: Any = RCLPY) -> Any:
    results = [] if box is None else [_hypothesis(types, name, score)]
    return types("vision_msgs/msg/Detection2D", header=header, results=results, bbox=_bbox(types, box),
                 id=str(det_id))


def detections_msg(dets: Any, header: Any, ids: Optional[Sequence[str]] = None,
                   detection_header: Any = None, types: Any = RCLPY) -> Any:
    """model ``Detections`` -> vision_msgs/Detection2DArray (class name as class_id).

    The array gets ``header``; each Detection2D ``detection_header`` (default the same;
    for keyframe detections the keyframe image's header: boxes are in its pixels)."""
    dh = header if detection_header is None else detection_header
    return types("vision_msgs/msg/Detection2DArray", header=header, detections=[
        _detection(dh, dets.boxes[i], dets.name(i), float(dets.scores[i]), ids[i] if ids is not None else "", types)
        for i in range(len(dets))])


def _finite(x: Optional[float], default: float) -> float:
    return default if x is None or not math.isfinite(float(x)) else float(x)


def scores_are_probabilities(model: Any) -> bool:
    """Whether ``model`` compares the change head's calibrated probability with its change threshold
    (``change_score: probability``): the ``change_probability`` flag of ``changes_msg`` / ``result_msgs``."""
    return str(getattr(getattr(model, "cfg", None), "change_score", "distance")) == "probability"


def _probability(c: Any, matched: bool, probability: bool, none: float) -> float:
    """The change head's probability of a matched pair (what the threshold is compared with), else ``none``."""
    p = getattr(c, "change_score", float("nan"))
    if not (matched and probability) or p is None or not math.isfinite(float(p)):
        return none
    return min(1.0, max(0.0, float(p)))


def _change(c: Any, result: Any, header: Any, key_header: Any, no_distance: float, types: Any,
            probability: bool = False, no_probability: float = -1.0) -> Any:
    oid = result.map_object_ids[c.keyframe_index] if c.keyframe_index >= 0 else ""
    matched = c.live_index >= 0 and c.keyframe_index >= 0
    return types("objcd_msgs/msg/ObjectChange", status=int(c.status),
                 live=_detection(header, c.live_box, c.live_class, c.live_score, "", types),
                 keyframe=_detection(key_header, c.keyframe_box, c.keyframe_class, c.keyframe_score, oid, types),
                 live_index=int(c.live_index), keyframe_index=int(c.keyframe_index), map_object_id=oid,
                 match_confidence=_finite(c.confidence, 0.0),
                 change_distance=_finite(c.distance, no_distance) if matched else no_distance,
                 change_probability=_probability(c, matched, probability, no_probability))


def changes_msg(result: Any, header: Any, types: Any = RCLPY, change_probability: bool = False) -> Any:
    """``PipelineResult`` -> objcd_msgs/ObjectChangeArray (no NaN: NO_DISTANCE for unmatched).
    ``change_probability``: the model compares the change head's probability with its threshold
    (``cfg.change_score == "probability"``): it goes into each matched pair's change_probability
    (NO_PROBABILITY otherwise)."""
    kf = result.keyframe
    key_header = header_msg(kf.stamp_ns, kf.frame_id, types)
    F = np.zeros(9) if result.F is None else np.asarray(result.F, np.float64).reshape(9)
    no_distance = float(types.const("objcd_msgs/msg/ObjectChange", "NO_DISTANCE"))
    no_p = float(types.const("objcd_msgs/msg/ObjectChange", "NO_PROBABILITY"))
    return types("objcd_msgs/msg/ObjectChangeArray", header=header, keyframe_header=key_header,
                 map_keyframe_id=kf.keyframe_id, fundamental_source=int(result.f_source),
                 fundamental_matrix=types.f64([v if math.isfinite(v) else 0.0 for v in F]),
                 inlier_count=int(max(0, result.inliers)) if int(result.f_source) == 2 else 0,
                 changes=[_change(c, result, header, key_header, no_distance, types, change_probability, no_p)
                          for c in result.change.changes])


def _image_msg(arr: np.ndarray, header: Any, encoding: str, types: Any = RCLPY) -> Any:
    arr = np.ascontiguousarray(arr)
    return types("sensor_msgs/msg/Image", header=header, height=int(arr.shape[0]), width=int(arr.shape[1]),
                 encoding=encoding, is_bigendian=0, step=int(arr.shape[1] * (arr.shape[2] if arr.ndim == 3 else 1)),
                 data=types.u8(arr))


def mask_msg(mask: np.ndarray, header: Any, types: Any = RCLPY) -> Any:
    """uint8 (H, W) 0/255 mask -> sensor_msgs/Image mono8."""
    return _image_msg(np.asarray(mask, np.uint8), header, "mono8", types)


def rgb_image_msg(rgb: np.ndarray, header: Any, types: Any = RCLPY) -> Any:
    return _image_msg(np.asarray(rgb, np.uint8), header, "rgb8", types)


def debug_image_msg(result: Any, live_bgr: np.ndarray, keyframe_bgr: np.ndarray, header: Any,
                    types: Any = RCLPY) -> Any:
    """rgb8 debug view (``objcd_ros.pipeline.debug.render_debug``)."""
    from ..pipeline.debug import render_debug

    return rgb_image_msg(render_debug(result.change, live_bgr, keyframe_bgr, result.f_source.name), header, types)


def debug_msgs(result: Any, live_bgr: np.ndarray, keyframe_bgr: np.ndarray, header: Any, raw: bool = True,
               jpeg_quality: int = 0, types: Any = RCLPY) -> Dict[str, Any]:
    """The debug view rendered once: ``debug_image`` (rgb8) when ``raw``, and
    ``debug_image/compressed`` (sensor_msgs/CompressedImage, JPEG) when ``jpeg_quality`` > 0."""
    from ..pipeline.debug import encode_debug, render_debug_bgr

    bgr = render_debug_bgr(result.change, live_bgr, keyframe_bgr, result.f_source.name)
    out: Dict[str, Any] = {}
    if raw:
        out["debug_image"] = rgb_image_msg(bgr[:, :, ::-1], header, types)
    if jpeg_quality > 0:
        jpeg = np.frombuffer(encode_debug(bgr, ".jpg", jpeg_quality), np.uint8)
        # "jpeg": image_transport's compressed format name for a colour JPEG
        out["debug_image/compressed"] = types("sensor_msgs/msg/CompressedImage", header=header, format="jpeg",
                                              data=types.u8(jpeg))
    return out


def label_info_msg(class_names: Sequence[str], header: Any, threshold: float, types: Any = RCLPY) -> Any:
    """vision_msgs/LabelInfo: class_id i <-> class_names[i] (the model's classes); ``threshold``
    the effective detector score threshold (``ChangePipeline.settings.score_threshold``)."""
    return types("vision_msgs/msg/LabelInfo", header=header, threshold=float(threshold), class_map=[
        types("vision_msgs/msg/VisionClass", class_id=i, class_name=str(n)) for i, n in enumerate(class_names)])


def skip_diagnostics_msg(stamp: int, frame_id: str, reason: str, detail: str, types: Any = RCLPY) -> Any:
    """diagnostic_msgs/DiagnosticArray (one WARN status) saying why a frame gave no result."""
    status = "diagnostic_msgs/msg/DiagnosticStatus"
    kv = "diagnostic_msgs/msg/KeyValue"
    st = types(status, level=types.byte(types.const(status, "WARN")), name="change_node: skipped frame",
               message=f"{reason}: {detail}" if detail else reason, hardware_id=str(frame_id),
               values=[types(kv, key="reason", value=reason), types(kv, key="stamp_ns", value=str(stamp))])
    return types("diagnostic_msgs/msg/DiagnosticArray", header=header_msg(stamp, frame_id, types), status=[st])


def result_msgs(result: Any, live_bgr: Optional[np.ndarray] = None, keyframe_bgr: Optional[np.ndarray] = None,
                debug: bool = True, debug_raw: bool = True, debug_jpeg_quality: int = 0,
                types: Any = RCLPY, change_probability: bool = False) -> Dict[str, Any]:
    """Every per-frame output of a ``PipelineResult``, keyed by the node's topic names
    (``detections``, ``keyframe_detections``, ``changes``, ``change_mask``,
    ``keyframe_change_mask``, and with ``debug`` and both images ``debug_image`` (``debug_raw``)
    and ``debug_image/compressed`` (``debug_jpeg_quality`` > 0)), all with the live image's header;
    ``change_probability`` as in ``changes_msg``."""
    header = header_msg(result.stamp_ns, result.frame_id, types)
    ch = result.change
    key_header = header_msg(result.keyframe.stamp_ns, result.keyframe.frame_id, types)
    out = {"detections": detections_msg(ch.live, header, types=types),
           "keyframe_detections": detections_msg(ch.keyframe, header, result.map_object_ids, key_header, types),
           "changes": changes_msg(result, header, types, change_probability),
           "change_mask": mask_msg(ch.live_mask, header, types),
           "keyframe_change_mask": mask_msg(ch.keyframe_mask, header, types)}
    if debug and live_bgr is not None and keyframe_bgr is not None:
        out.update(debug_msgs(result, live_bgr, keyframe_bgr, header, debug_raw, debug_jpeg_quality, types))
    return out


__all__: List[str] = [
    "RCLPY", "RclpyTypes", "RosbagsTypes", "changes_msg", "debug_image_msg", "debug_msgs", "detections_msg",
    "header_msg", "label_info_msg", "mask_msg", "result_msgs", "rgb_image_msg", "scores_are_probabilities",
    "skip_diagnostics_msg"]
