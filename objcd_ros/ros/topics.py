"""change_node's topic names and ``change_node --help`` (no rclpy).

The live input names follow the usual camera driver layout (``camera/image_raw``,
``camera/camera_info``) and are the topics ``objcd synth-bag`` writes, so a node
in the root namespace and ``objcd play bags/drive`` meet without remaps. Every
name is relative: ``-r __ns:=/cam0`` moves them all, ``-r camera/image_raw:=/x``
moves one (docs/node.md "Remaps").
"""
from __future__ import annotations

from typing import Dict, List, Tuple

from ..pipeline import params as P

#: live inputs: key -> relative topic (compressed input: IMAGE + "/compressed")
LIVE_TOPICS: Dict[str, str] = {"image": "camera/image_raw", "camera_info": "camera/camera_info",
                               "pose": "camera/pose", "detections": "camera/detections"}
#: latched keyframe inputs (reliable, transient-local)
KEYFRAME_TOPICS: Dict[str, str] = {"image": "keyframe/image", "camera_info": "keyframe/camera_info",
                                   "pose": "keyframe/pose", "detections": "keyframe/external_detections"}
COMPRESSED_SUFFIX = "/compressed"

#: (topic, type, what) of every topic the node uses
TOPIC_TABLE: List[Tuple[str, str, str]] = [
    (LIVE_TOPICS["image"], "sensor_msgs/Image", "live frames (input_transport raw)"),
    (LIVE_TOPICS["image"] + COMPRESSED_SUFFIX, "sensor_msgs/CompressedImage", "live frames (input_transport compressed)"),
    (LIVE_TOPICS["camera_info"], "sensor_msgs/CameraInfo", "live intrinsics (use_camera_info)"),
    (LIVE_TOPICS["pose"], "geometry_msgs/PoseStamped", "live camera pose T_map_cam (use_pose)"),
    (LIVE_TOPICS["detections"], "vision_msgs/Detection2DArray", "live boxes (detection_source external)"),
    (KEYFRAME_TOPICS["image"] + "[/compressed]", "sensor_msgs/Image | CompressedImage", "map keyframes (latched)"),
    (KEYFRAME_TOPICS["camera_info"], "sensor_msgs/CameraInfo", "keyframe intrinsics (latched)"),
    (KEYFRAME_TOPICS["pose"], "geometry_msgs/PoseStamped", "keyframe pose (latched)"),
    (KEYFRAME_TOPICS["detections"], "vision_msgs/Detection2DArray", "keyframe boxes (latched, external)"),
    ("detections", "vision_msgs/Detection2DArray", "out: live objects"),
    ("keyframe_detections", "vision_msgs/Detection2DArray", "out: keyframe objects (id = map object id)"),
    ("changes", "objcd_msgs/ObjectChangeArray", "out: one status per object"),
    ("change_mask", "sensor_msgs/Image", "out: mono8 live change mask"),
    ("keyframe_change_mask", "sensor_msgs/Image", "out: mono8 keyframe change mask"),
    ("debug_image", "sensor_msgs/Image", "out: rgb8, keyframe | live (publish_debug_image)"),
    ("debug_image/compressed", "sensor_msgs/CompressedImage", "out: the same view as JPEG (debug_jpeg_quality); lighter over default DDS"),
    ("label_info", "vision_msgs/LabelInfo", "out: class ids and names (latched)"),
    ("map_changes", "objcd_msgs/MapLandmarkArray", "out: the object map's landmarks this frame gave evidence for "
                                                    "(map_db)"),
    ("map_markers", "visualization_msgs/MarkerArray", "out: every held landmark in the map frame, coloured by "
                                                       "status, with a label (map_db)"),
    ("/diagnostics", "diagnostic_msgs/DiagnosticArray", "out: rates, latency, every counted skip"),
]


def _range_text(p: P.Param) -> str:
    if p.choices is not None:
        return "one of " + " | ".join(repr(c) for c in p.choices)
    if p.range is not None:
        own = f" or {P.MODEL_OWN:g}" if p.model_own else ""
        return f"[{p.range[0]}, {p.range[1]}]{own}"
    return ""


def usage_text() -> str:
    """What ``change_node --help`` prints: the command line, every parameter, every topic."""
    lines = ["usage: change_node [--help] [--ros-args [-p NAME:=VALUE]... [--params-file FILE] [-r FROM:=TO]...]",
             "",
             "OBJ-CDNet change detection between live frames and map keyframes (a ROS 2 lifecycle node).",
             "--help prints this and exits without starting a node. Full page: docs/node.md.",
             "",
             "parameters (name, type, default, range; * = changes at run time, the rest apply at the next configure):"]
    for name, p in P.PARAMS.items():
        mark = "*" if p.runtime else " "
        lines.append(f"  {mark}{name:<26} {p.type.__name__:<5} {p.default!r:<26} {_range_text(p)}")
        lines.append(f"      {p.description}")
    lines += ["", "topics (relative to the node's namespace; remap with -r FROM:=TO):"]
    for topic, typ, what in TOPIC_TABLE:
        lines.append(f"  {topic:<34} {typ:<36} {what}")
    lines += ["", "example: change_node --ros-args -p map_bag:=bags/map   (then: objcd play bags/drive)",
              "real camera: change_node --ros-args -r camera/image_raw:=/my_cam/image_raw "
              "-r camera/camera_info:=/my_cam/camera_info"]
    return "\n".join(line.rstrip() for line in lines)


def wants_help(argv: List[str]) -> bool:
    """``-h`` / ``--help`` before any ``--ros-args``."""
    user = argv[: argv.index("--ros-args")] if "--ros-args" in argv else argv
    return any(a in ("-h", "--help") for a in user)


def topic_table_md() -> str:
    """The topic table of docs/node.md."""
    rows = ["| topic | type | what |", "|---|---|---|"]
    rows += [f"| `{t}` | {typ.replace('|', '/')} | {what} |" for t, typ, what in TOPIC_TABLE]
    return "\n".join(rows)
