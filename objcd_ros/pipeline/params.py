"""The change node's parameters as data (rclpy-free), so the node and replay read
``config/change_node.yaml`` the same way and validate it with the same messages.

``PARAMS``: name -> ``Param`` (type, default, description, range or choices,
whether it can change at run time). ``validate(name, value)`` -> error text or
None; ``load_yaml(path)`` reads a ROS 2 parameter file (``<node>: ros__parameters:``
or a flat mapping) and validates every entry; ``pipeline_config(values)`` and
``threshold_kwargs(values)`` turn values into what ``ChangePipeline`` takes.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

from ..model.config import METHODS
from .core import PipelineConfig
from .fundamental import EstimationSettings

Number = Union[int, float]


@dataclass(frozen=True)
class Param:
    type: type  # bool, int, float or str
    default: Any
    description: str
    range: Optional[Tuple[Number, Number]] = None  # inclusive
    choices: Optional[Sequence[str]] = None
    runtime: bool = False  # may change while the node runs (set_parameters)
    pattern: Optional[str] = None  # str values must match (re.fullmatch)
    model_own: bool = False  # MODEL_OWN (-1) is accepted and means the value in the model file


#: a threshold parameter at this value uses the model file's own (what objcd tune / export-model --set chose)
MODEL_OWN = -1.0


def _p(*a: Any, **k: Any) -> Param:
    return Param(*a, **k)


PARAMS: Dict[str, Param] = {
    # node life
    "autostart": _p(bool, True, "configure and activate on start (false: wait for a lifecycle manager)"),
    # model
    "model_path": _p(str, "", "OBJ-CDNet weights (.safetensors, config .yaml beside it); empty = the shipped "
                              "default model"),
    "model_config": _p(str, "", "model config YAML overriding the one beside the weights; empty = none"),
    "threads": _p(int, 0, "torch CPU threads; 0 = torch's default", (0, 256)),
    "device": _p(str, "cpu", "torch device: cpu, cuda or cuda:N (cuda untested: no GPU here)",
                 pattern=r"cpu|cuda(:\d+)?"),
    "method": _p(str, "", "matching method nn | enn | gmn | egmnet_fc | egmnet_dt (hyphens accepted); "
                          "empty = the model's own", choices=("",) + tuple(METHODS)),
    "gamma": _p(float, MODEL_OWN, "matching confidence threshold (matched when confidence > gamma); "
                                  "-1 = the model's own", (0.0, 1.0), runtime=True, model_own=True),
    "change_threshold": _p(float, MODEL_OWN, "change score above which a matched pair is CHANGED (the "
                                             "model's change_score: the shipped model's is a probability); "
                                             "-1 = the model's own", (0.0, 100.0), runtime=True, model_own=True),
    "epipolar_mu": _p(float, 2.0, "epipolar weight spread mu_D in box sizes of the match gate and position prior "
                      "(and of the node affinity unless the model sets affinity_mu); 0 = the std of D", (0.0, 1000.0),
                      runtime=True),
    "score_threshold": _p(float, MODEL_OWN, "detector score threshold (model detections); -1 = the model's own",
                          (0.0, 1.0), runtime=True, model_own=True),
    "max_objects": _p(int, 50, "objects per image kept (highest scores)", (1, 500), runtime=True),
    "detection_source": _p(str, "model", "model = our detector; external = boxes from camera/detections (vision_msgs/Detection2DArray)",
                           choices=("model", "external")),
    "class_map": _p(str, "", "external detections: their class_id -> our category, a .yaml/.json file or "
                             "inline \"2=car,9=traffic_light\"; unmapped ids are dropped and counted; empty = "
                             "use class_id as it is"),
    # keyframes
    "map_bag": _p(str, "", "rosbag2 folder (MCAP or sqlite3) with map keyframes loaded at configure; empty = none"),
    "map_image_topic": _p(str, "/map/camera/image_raw", "map bag: keyframe image topic (Image or CompressedImage)"),
    "map_camera_info_topic": _p(str, "/map/camera/camera_info", "map bag: keyframe CameraInfo topic"),
    "map_pose_topic": _p(str, "/map/camera/pose", "map bag: keyframe PoseStamped topic (T_map_cam)"),
    "map_detections_topic": _p(str, "", "map bag: keyframe Detection2DArray topic (external detections)"),
    # the object map (docs/node.md "The node on the map")
    "map_db": _p(str, "", "object map store (MAP.db path or postgresql:// URL) read at configure: landmarks near the "
                          "held keyframes (and later ones), map_changes / map_markers per frame; empty = off"),
    "map_db_write": _p(bool, False, "append this node's map evidence to map_db (one live drive per activation, "
                                    "a writer thread, one transaction per map_db_batch_frames frames)"),
    "map_db_batch_frames": _p(int, 10, "map_db_write: frames per store transaction (a killed node loses at most "
                                       "the batch not yet committed)", (1, 100000)),
    "map_db_queue_batches": _p(int, 4, "map_db_write: batches waiting for the writer; when full the evidence stays "
                                       "in the next batch (counted in map_db_batches_deferred)", (1, 1000)),
    "map_max_landmarks": _p(int, 200000, "map_db: landmarks held at most (counted before they are read; more "
                                         "is a configure error, or a logged error for a keyframe received later)", (1, 10_000_000)),
    "map_params": _p(str, "", "map_db: the object map's thresholds (docs/map.md, Thresholds) from a YAML file of "
                              "NAME: VALUE, read at configure; empty = the defaults"),
    "map_frame": _p(str, "", "frame id of map_markers and map_changes positions; empty = the live pose's "
                             "frame_id (\"map\" without one)"),
    "keyframe_capacity": _p(int, 200, "keyframes held (oldest dropped first; also bounded by keyframe_memory_mb)",
                            (1, 20000)),
    "keyframe_memory_mb": _p(int, 2048, "memory the held keyframes may use, MiB (image + encoding + F features: "
                                        "about 1 MiB per 640x360 keyframe + 20 kB per object); the oldest are "
                                        "dropped beyond it",
                             (16, 262144)),
    "keyframe_max_distance_m": _p(float, 10.0, "association: max camera distance to a keyframe, m",
                                  (0.0, 100000.0), runtime=True),
    "keyframe_max_angle_deg": _p(float, 45.0, "association: max angle between optical axes, deg", (0.0, 180.0),
                                 runtime=True),
    # geometry and visibility
    "f_estimation": _p(bool, True, "estimate F from the images when poses are missing", runtime=True),
    "f_feature": _p(str, "rootsift", "features for F estimation", choices=("rootsift", "sift", "orb")),
    "f_scale": _p(float, 0.5, "image scale for F-estimation features", (0.1, 1.0)),
    "f_max_features": _p(int, 2000, "features per image for F estimation", (50, 20000)),
    "visibility": _p(bool, True, "report OUT_OF_VIEW instead of DISAPPEARED when poses show the live camera "
                                 "could not see the object", runtime=True),
    "visibility_near_m": _p(float, 1.0, "nearest distance of a keyframe object along its viewing ray, m",
                            (0.01, 10000.0), runtime=True),
    "visibility_far_m": _p(float, 80.0, "farthest distance of a keyframe object along its viewing ray, m",
                           (0.02, 100000.0), runtime=True),
    # inputs
    "input_transport": _p(str, "raw", "raw = subscribe `image`; compressed = `image/compressed`",
                          choices=("raw", "compressed")),
    "use_camera_info": _p(bool, True, "pair images with `camera_info` (waited for once it has been seen)"),
    "use_pose": _p(bool, True, "pair images with `pose` (waited for once it has been seen)"),
    "sync_tolerance_s": _p(float, 0.02, "stamp pairing: 0 = exact stamps, else nearest within this, s",
                           (0.0, 10.0)),
    "sync_timeout_s": _p(float, 0.5, "how long an image waits for its companions, s", (0.0, 60.0)),
    "input_reliability": _p(str, "best_effort", "QoS of live inputs (sensor data, REP-2003: best_effort)",
                            choices=("best_effort", "reliable")),
    "input_depth": _p(int, 5, "QoS depth of live inputs", (1, 1000)),
    "output_reliability": _p(str, "reliable", "QoS of outputs", choices=("best_effort", "reliable")),
    "output_depth": _p(int, 5, "QoS depth of outputs", (1, 1000)),
    "queue_size": _p(int, 1, "frames waiting for the worker; older ones are dropped (latest frame wins)",
                     (1, 100)),
    "publish_debug_image": _p(bool, True, "publish `debug_image` (rgb8, both views side by side) and "
                                          "`debug_image/compressed` (JPEG), each only while subscribed", runtime=True),
    "debug_jpeg_quality": _p(int, 80, "JPEG quality of `debug_image/compressed`", (1, 100), runtime=True),
    # resource limits (docs/robustness.md)
    "max_image_pixels": _p(int, 3840 * 2160, "frames and keyframes with more pixels are refused before decoding "
                                             "(counted as image_too_large); default 4K UHD", (1, 1 << 28)),
    "max_chunk_bytes": _p(int, 64 << 20, "bags (map_bag, replay): MCAP chunks and messages larger than this "
                                         "are skipped and reported, not decompressed (bad_chunk)", (1 << 16, 1 << 34)),
    "diagnostics_period_s": _p(float, 1.0, "period of /diagnostics, s", (0.05, 60.0), runtime=True),
    "no_image_warn_s": _p(float, 5.0, "warn (log + /diagnostics) when active and no image arrived for this long, s; "
                                      "0 = never", (0.0, 3600.0), runtime=True),
}


def normalize(name: str, value: Any) -> Any:
    """Value in its canonical form (method hyphens -> underscores)."""
    if name == "method" and isinstance(value, str):
        return value.replace("-", "_").lower()
    return value


def validate(name: str, value: Any) -> Optional[str]:
    """None when ``value`` is acceptable for ``name``, else one clear sentence."""
    p = PARAMS.get(name)
    if p is None:
        return f"unknown parameter {name!r}"
    value = normalize(name, value)
    if p.type is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, p.type) or (p.type is not bool and isinstance(value, bool)):
        return f"{name} must be a {p.type.__name__}, got {value!r}"
    if p.range is not None and not (p.model_own and value == MODEL_OWN):
        lo, hi = p.range
        if not (lo <= value <= hi):  # also refuses NaN
            own = f" or {MODEL_OWN:g} (the model's own)" if p.model_own else ""
            return f"{name} must be in [{lo}, {hi}]{own}, got {value!r}"
    if p.choices is not None and value not in p.choices:
        return f"{name} must be one of {[c for c in p.choices if c] or list(p.choices)}, got {value!r}"
    if p.pattern is not None and not re.fullmatch(p.pattern, value):
        return f"{name} {value!r} is not valid ({p.description})"
    if name == "map_params" and value:
        from ..mapping.map_params import load_map_params

        try:
            load_map_params(value)
        except ValueError as exc:
            return f"map_params: {exc}"
    if name == "class_map":
        from .class_map import parse_class_map

        try:
            parse_class_map(value)
        except (OSError, ValueError) as exc:
            return f"class_map: {exc}"
    return None


def check_all(values: Mapping[str, Any]) -> Optional[str]:
    """Cross-parameter checks (after each one is valid on its own)."""
    if values["visibility_near_m"] >= values["visibility_far_m"]:
        return (f"visibility_near_m ({values['visibility_near_m']}) must be below visibility_far_m "
                f"({values['visibility_far_m']})")
    return None


def defaults() -> Dict[str, Any]:
    return {k: p.default for k, p in PARAMS.items()}


def apply(values: Mapping[str, Any], changes: Mapping[str, Any]) -> Dict[str, Any]:
    """``values`` updated with ``changes``, each validated and put in its canonical form, then
    cross-checked (node start, node parameter changes, replay --set); ValueError says what is wrong."""
    out = dict(values)
    for name, value in changes.items():
        err = validate(name, value)
        if err:
            raise ValueError(err)
        out[name] = float(value) if PARAMS[name].type is float else normalize(name, value)
    err = check_all(out)
    if err:
        raise ValueError(err)
    return out


def load_yaml(path: Union[str, Path], node_name: str = "change_node") -> Dict[str, Any]:
    """Defaults updated from a ROS 2 parameter YAML file; raises ValueError naming the bad entry."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).strip().splitlines()[0]
        raise ValueError(f"{path}: not valid YAML{where}: {problem}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a mapping")
    for key in (node_name, f"/{node_name}", "/**"):
        if isinstance(data.get(key), dict) and "ros__parameters" in data[key]:
            data = data[key]["ros__parameters"]
            if not isinstance(data, dict):
                raise ValueError(f"{path}: {key}.ros__parameters must be a mapping of parameter "
                                 f"names to values, not {type(data).__name__}")
            break
    try:
        return apply(defaults(), data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def pipeline_config(values: Mapping[str, Any]) -> PipelineConfig:
    from .class_map import parse_class_map

    return PipelineConfig(
        class_map=parse_class_map(values.get("class_map", "")),
        detection_source=values["detection_source"], keyframe_capacity=int(values["keyframe_capacity"]),
        keyframe_max_bytes=int(values["keyframe_memory_mb"]) << 20,
        assoc_max_distance_m=float(values["keyframe_max_distance_m"]),
        assoc_max_angle_deg=float(values["keyframe_max_angle_deg"]), visibility=bool(values["visibility"]),
        near_m=float(values["visibility_near_m"]), far_m=float(values["visibility_far_m"]),
        max_image_pixels=int(values.get("max_image_pixels", PARAMS["max_image_pixels"].default)),
        estimation=EstimationSettings(enabled=bool(values["f_estimation"]), feature=values["f_feature"],
                                      max_features=int(values["f_max_features"]), scale=float(values["f_scale"])))


def threshold_kwargs(values: Mapping[str, Any]) -> Dict[str, Any]:
    """``ChangePipeline.set_thresholds`` keywords of the parameters present in ``values``
    (MODEL_OWN and an empty method are passed on: the pipeline resolves them)."""
    names = {"gamma": "gamma", "change_threshold": "change_threshold", "score_threshold": "score_threshold",
             "max_objects": "max_objects", "method": "method", "keyframe_max_distance_m": "assoc_max_distance_m",
             "keyframe_max_angle_deg": "assoc_max_angle_deg", "visibility_near_m": "near_m",
             "visibility_far_m": "far_m"}
    out = {names[k]: v for k, v in values.items() if k in names}
    if "epipolar_mu" in values:
        out["mu"] = "std" if float(values["epipolar_mu"]) == 0.0 else float(values["epipolar_mu"])
    return out
