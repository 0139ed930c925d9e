"""Pipeline results -> ROS messages (imports the rclpy message packages when called).

``header_msg``, ``detections_msg`` (vision_msgs/Detection2DArray), ``changes_msg``
(objcd_msgs/ObjectChangeArray), ``mask_msg`` (mono8), ``rgb_image_msg`` /
``debug_image_msg`` (rgb8), ``label_info_msg`` (vision_msgs/LabelInfo), and
``result_msgs(result, live_bgr, keyframe_bgr)`` -> dict topic -> message with
every message carrying the live image's header. The input side (messages ->
``Frame``, no rclpy) is ``objcd_ros.pipeline.messages``.
"""
from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence

import numpy as np


def header_msg(stamp: int, frame_id: str) -> Any:
    from std_msgs.msg import Header

    h = Header()
    h.stamp.sec, h.stamp.nanosec = int(stamp // 1_000_000_000), int(stamp % 1_000_000_000)
    h.frame_id = str(frame_id)
    return h


def _detection(header: Any, box: Any, name: Optional[str], score: Optional[float], det_id: str = "") -> Any:
    from vision_msgs.msg import Detection2D, ObjectHypothesisWithPose

    d = Detection2D()
    d.header = header
    if box is not None:
        x0, y0, x1, y1 = (float(v) for v in box)
        d.bbox.center.position.x, d.bbox.center.position.y = (x0 + x1) / 2, (y0 + y1) / 2
        d.bbox.size_x, d.bbox.size_y = x1 - x0, y1 - y0
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id = str(name)
        h.hypothesis.score = float(score if score is not None else 1.0)
        d.results = [h]
    d.id = det_id
    return d


def detections_msg(dets: Any, header: Any, ids: Optional[Sequence[str]] = None,
                   detection_header: Any = None) -> Any:
    """model ``Detections`` -> vision_msgs/Detection2DArray (class name as class_id).

    The array gets ``header``; each Detection2D ``detection_header`` (default the same;
    for keyframe detections the keyframe image's header: boxes are in its pixels)."""
    from vision_msgs.msg import Detection2DArray

    msg = Detection2DArray()
    msg.header = header
    dh = header if detection_header is None else detection_header
    msg.detections = [_detection(dh, dets.boxes[i], dets.name(i), float(dets.scores[i]),
                                 ids[i] if ids is not None else "") for i in range(len(dets))]
    return msg


def _finite(x: Optional[float], default: float) -> float:
    return default if x is None or not math.isfinite(float(x)) else float(x)


def changes_msg(result: Any, header: Any) -> Any:
    """``PipelineResult`` -> objcd_msgs/ObjectChangeArray (no NaN: NO_DISTANCE for unmatched)."""
    from objcd_msgs.msg import ObjectChange, ObjectChangeArray

    msg = ObjectChangeArray()
    msg.header = header
    kf = result.keyframe
    msg.keyframe_header = header_msg(kf.stamp_ns, kf.frame_id)
    msg.map_keyframe_id = kf.keyframe_id
    msg.fundamental_source = int(result.f_source)
    F = np.zeros(9) if result.F is None else np.asarray(result.F, np.float64).reshape(9)
    msg.fundamental_matrix = [float(v) if math.isfinite(v) else 0.0 for v in F]
    msg.inlier_count = int(max(0, result.inliers)) if int(result.f_source) == 2 else 0
    key_header = msg.keyframe_header
    out = []
    for c in result.change.changes:
        oc = ObjectChange()
        oc.status = int(c.status)
        oc.live_index, oc.keyframe_index = int(c.live_index), int(c.keyframe_index)
        oc.live = _detection(header, c.live_box, c.live_class, c.live_score)
        oid = result.map_object_ids[c.keyframe_index] if c.keyframe_index >= 0 else ""
        oc.keyframe = _detection(key_header, c.keyframe_box, c.keyframe_class, c.keyframe_score, oid)
        oc.map_object_id = oid
        oc.match_confidence = _finite(c.confidence, 0.0)
        matched = c.live_index >= 0 and c.keyframe_index >= 0
        oc.change_distance = _finite(c.distance, ObjectChange.NO_DISTANCE) if matched else ObjectChange.NO_DISTANCE
        out.append(oc)
    msg.changes = out
    return msg


def _image_msg(arr: np.ndarray, header: Any, encoding: str) -> Any:
    from sensor_msgs.msg import Image

    arr = np.ascontiguousarray(arr)
    msg = Image()
    msg.header = header
    msg.height, msg.width = int(arr.shape[0]), int(arr.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(arr.shape[1] * (arr.shape[2] if arr.ndim == 3 else 1))
    msg.data = arr.tobytes()
    return msg


def mask_msg(mask: np.ndarray, header: Any) -> Any:
    """uint8 (H, W) 0/255 mask -> sensor_msgs/Image mono8."""
    return _image_msg(np.asarray(mask, np.uint8), header, "mono8")


def rgb_image_msg(rgb: np.ndarray, header: Any) -> Any:
    return _image_msg(np.asarray(rgb, np.uint8), header, "rgb8")


def debug_image_msg(result: Any, live_bgr: np.ndarray, keyframe_bgr: np.ndarray, header: Any) -> Any:
    """rgb8 debug view (``objcd_ros.pipeline.debug.render_debug``)."""
    from ..pipeline.debug import render_debug

    return rgb_image_msg(render_debug(result.change, live_bgr, keyframe_bgr, result.f_source.name), header)


def label_info_msg(class_names: Sequence[str], header: Any, threshold: float) -> Any:
    """vision_msgs/LabelInfo: class_id i <-> class_names[i] (the model's classes)."""
    from vision_msgs.msg import LabelInfo, VisionClass

    msg = LabelInfo()
    msg.header = header
    msg.class_map = [VisionClass(class_id=i, class_name=str(n)) for i, n in enumerate(class_names)]
    msg.threshold = float(threshold)
    return msg


def result_msgs(result: Any, live_bgr: Optional[np.ndarray] = None, keyframe_bgr: Optional[np.ndarray] = None,
                debug: bool = True) -> Dict[str, Any]:
    """Every per-frame output of a ``PipelineResult``, keyed by the node's topic names
    (``detections``, ``keyframe_detections``, ``changes``, ``change_mask``,
    ``keyframe_change_mask``, and ``debug_image`` when both images are given), all with
    the live image's header."""
    header = header_msg(result.stamp_ns, result.frame_id)
    ch = result.change
    out = {"detections": detections_msg(ch.live, header),
           "keyframe_detections": detections_msg(ch.keyframe, header, result.map_object_ids,
                                                  header_msg(result.keyframe.stamp_ns, result.keyframe.frame_id)),
           "changes": changes_msg(result, header),
           "change_mask": mask_msg(ch.live_mask, header),
           "keyframe_change_mask": mask_msg(ch.keyframe_mask, header)}
    if debug and live_bgr is not None and keyframe_bgr is not None:
        out["debug_image"] = debug_image_msg(result, live_bgr, keyframe_bgr, header)
    return out


__all__: List[str] = [
    "changes_msg", "debug_image_msg", "detections_msg", "header_msg", "label_info_msg", "mask_msg",
    "result_msgs", "rgb_image_msg"]
