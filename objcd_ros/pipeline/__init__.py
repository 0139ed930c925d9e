"""The rclpy-free core shared by ``change_node`` and offline replay (stable API).

    from objcd_ros.pipeline import ChangePipeline, Frame, PipelineConfig
    pipe = ChangePipeline(model, PipelineConfig())
    pipe.add_keyframe(Frame(stamp_ns, "map_cam", bgr, K, T_map_cam))   # -> Keyframe | Skip
    out = pipe.process(Frame(stamp_ns, "cam", bgr, K, T_map_cam))      # -> PipelineResult | Skip
    if out.ok: out.change.changes, out.F, out.f_source, out.timings_ms ...
    else: out.reason (a SkipReason), out.detail

- ``frame``: ``Frame`` (BGR uint8 image, K, pose ``T_map_cam`` of the optical frame)
  and ``ExternalDetections``;
- ``keyframes``: ``KeyframeStore`` (bounded; association by position and viewing
  direction within thresholds when poses exist, else the latest keyframe);
- ``fundamental``: F from poses + K, else estimated (keyframe features cached), else NONE;
- ``visibility``: OUT_OF_VIEW for keyframe objects the live camera could not see;
- ``skip``: the fixed ``SkipReason`` codes (table in its docstring);
- ``core``: ``ChangePipeline``, ``PipelineConfig``, ``PipelineResult``;
- ``params``: the node's parameters as data (``PARAMS``, ``validate``, ``load_yaml``,
  ``pipeline_config``, ``threshold_kwargs``) so replay reads config/change_node.yaml alike;
- ``model_loading``: ``load_model(path, config, device, method)`` -> ``LoadedModel``;
- ``messages``: ROS messages (rclpy or rosbags objects, duck-typed) -> ``Frame``;
- ``map_bag``: ``read_keyframes`` (map keyframes from a rosbag2 bag, with rosbags);
- ``debug``: ``render_debug`` (the rgb8 side-by-side view).
Model code (torch) is loaded only when a pipeline is built.
"""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    "Frame": "frame", "ExternalDetections": "frame",
    "Keyframe": "keyframes", "KeyframeStore": "keyframes", "keyframe_id_for": "keyframes",
    "FSource": "fundamental", "FundamentalChoice": "fundamental", "EstimationSettings": "fundamental",
    "ray_visible": "visibility", "rays_visible": "visibility",
    "SkipReason": "skip", "Skip": "skip", "InputError": "skip",
    "ChangePipeline": "core", "PipelineConfig": "core", "PipelineResult": "core", "KeyframeInfo": "core",
    "DETECTION_SOURCES": "core", "load_model": "model_loading", "LoadedModel": "model_loading",
    "render_debug": "debug",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
