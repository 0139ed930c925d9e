"""The object map's per-frame outputs of the change node: ``map_changes``
(objcd_msgs/MapLandmarkArray) and ``map_markers`` (visualization_msgs/MarkerArray).

``map_changes_msg`` turns a ``mapping.live.FrameMap`` into a MapLandmarkArray with the
live image's header; ``markers_msg`` draws every held landmark (a cube of its size,
coloured by status, and a TEXT_VIEW_FACING label above it) in the map frame. Marker ids
are the landmark ids (namespace ``objcd_map`` for the cubes, ``objcd_map/labels`` for the
labels), and every array starts with a DELETEALL, so a landmark that is no longer held
disappears. No NaN: sentinels as documented in MapLandmark.msg.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Iterable, Tuple

from .convert import RCLPY

LANDMARK = "objcd_msgs/msg/MapLandmark"
STATUS_CODES = {"UNOBSERVED": 0, "UNCHANGED": 1, "CHANGED": 2, "APPEARED": 3, "DISAPPEARED": 4}
FRAME_CODES = {"same": 1, "changed": 2, "missed": 3}
#: RGBA per status (RViz / Foxglove): green, orange, blue, red, grey
COLOURS: Dict[str, Tuple[float, float, float, float]] = {
    "UNCHANGED": (0.1, 0.8, 0.2, 0.8), "CHANGED": (1.0, 0.55, 0.0, 0.9), "APPEARED": (0.2, 0.4, 1.0, 0.9),
    "DISAPPEARED": (0.9, 0.1, 0.1, 0.9), "UNOBSERVED": (0.6, 0.6, 0.6, 0.5)}
LABEL_HEIGHT_M = 0.4
NS, LABEL_NS = "objcd_map", "objcd_map/labels"


def _f(x: Any, none: float) -> float:
    return none if x is None or not math.isfinite(float(x)) else float(x)


def _point(X: Any, types: Any = RCLPY) -> Any:
    x, y, z = (0.0, 0.0, 0.0) if X is None else (float(v) for v in X)
    return types("geometry_msgs/msg/Point", x=x, y=y, z=z)


def landmark_msg(st: Any, types: Any = RCLPY) -> Any:
    """One ``live.LandmarkState`` -> objcd_msgs/MapLandmark."""
    lm = st.landmark
    t = st.totals
    return types(LANDMARK, status=STATUS_CODES.get(st.status, 0), id=str(lm.id), category=str(lm.category),
                 position=_point(lm.position, types), tentative=lm.X is None,
                 sigma_m=_f(lm.sigma_m, float(types.const(LANDMARK, "NO_SIGMA"))) if lm.X is not None
                 else float(types.const(LANDMARK, "NO_SIGMA")),
                 width_m=_f(lm.size_m[0], 0.0), height_m=_f(lm.size_m[1], 0.0),
                 confidence=min(1.0, max(0.0, _f(st.confidence, 0.0))),
                 evidence_same=int(t.same), evidence_changed=int(t.changed), evidence_missed=int(t.missed),
                 evidence_appeared=int(t.appeared), frame_evidence=FRAME_CODES[st.frame_kind],
                 live_index=int(st.live_index),
                 change_score=_f(st.change_score, float(types.const(LANDMARK, "NO_SCORE"))))


def map_changes_msg(fm: Any, header: Any, map_frame: str, drive_id: str, types: Any = RCLPY) -> Any:
    """A ``live.FrameMap`` -> objcd_msgs/MapLandmarkArray with ``header`` (the live image's)."""
    return types("objcd_msgs/msg/MapLandmarkArray", header=header, map_frame_id=str(map_frame),
                 drive_id=str(drive_id), landmarks_held=int(fm.held), landmarks_visible=int(fm.stats.visible),
                 landmarks_associated=int(fm.stats.associated),
                 landmarks=[landmark_msg(st, types) for st in fm.landmarks])


def _marker(header: Any, ns: str, mid: int, mtype: int, action: int, X: Any, scale: Tuple[float, float, float],
            colour: Tuple[float, float, float, float], text: str = "", types: Any = RCLPY) -> Any:
    """A visualization_msgs/Marker with every field given (rclpy and rosbags serialize the same)."""
    pose = types("geometry_msgs/msg/Pose", position=_point(X, types),
                 orientation=types("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0))
    return types("visualization_msgs/msg/Marker", header=header, ns=ns, id=int(mid), type=int(mtype),
                 action=int(action), pose=pose,
                 scale=types("geometry_msgs/msg/Vector3", x=scale[0], y=scale[1], z=scale[2]),
                 color=types("std_msgs/msg/ColorRGBA", r=colour[0], g=colour[1], b=colour[2], a=colour[3]),
                 lifetime=types("builtin_interfaces/msg/Duration", sec=0, nanosec=0), frame_locked=False,
                 points=[], colors=[], texture_resource="",
                 texture=types("sensor_msgs/msg/CompressedImage", header=header, format="", data=types.u8([])),
                 uv_coordinates=[], text=text, mesh_resource="",
                 mesh_file=types("visualization_msgs/msg/MeshFile", filename="", data=types.u8([])),
                 mesh_use_embedded_materials=False)


def markers_msg(landmarks: Iterable[Tuple[Any, str, float]], header: Any, types: Any = RCLPY) -> Any:
    """visualization_msgs/MarkerArray of (landmark, status, confidence) in the map frame (``header``):
    DELETEALL first, then per positioned landmark a CUBE (id = landmark id) and a TEXT_VIEW_FACING label."""
    M = "visualization_msgs/msg/Marker"
    cube, text = int(types.const(M, "CUBE")), int(types.const(M, "TEXT_VIEW_FACING"))
    add = int(types.const(M, "ADD"))
    out = [_marker(header, "", 0, cube, int(types.const(M, "DELETEALL")), None, (0.0, 0.0, 0.0),
                   (0.0, 0.0, 0.0, 0.0), types=types)]
    for lm, status, conf in landmarks:
        P = lm.position  # the reported position (the fitted 3D centre), not the association point
        if P is None:
            continue
        w, h = (max(0.05, _f(v, 0.5)) for v in lm.size_m)
        colour = COLOURS.get(status, COLOURS["UNOBSERVED"])
        out.append(_marker(header, NS, lm.id, cube, add, P, (w, w, h), colour, types=types))
        top = [float(P[0]), float(P[1]), float(P[2]) + h / 2 + LABEL_HEIGHT_M]
        out.append(_marker(header, LABEL_NS, lm.id, text, add, top, (0.0, 0.0, LABEL_HEIGHT_M), (1.0, 1.0, 1.0, 0.9),
                           f"{lm.id} {lm.category} {status} {conf:.2f}", types))
    return types("visualization_msgs/msg/MarkerArray", markers=out)
