"""The one place where the map imports the rest of objcd_ros (pipeline, bag readers, replay).

Everything the map needs from the detector / matcher / bag side goes through here:
parameter loading (as ``objcd replay``), the model and ``ChangePipeline`` (its results carry
the live frame's encoding, ``PipelineResult.live_view``), map
keyframes (``map_bag.read_keyframes``), drive frames paired by stamp (``map_bag.BagFrames``
over the damage-tolerant ``BagReader``, as replay and the node), RoI embeddings and the
change net on given pairs. No rclpy.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np

from ..pipeline import ChangePipeline, load_model
from ..pipeline import params as P
from ..pipeline.frame import Frame
from ..pipeline.skip import SkipReason
from ..pipeline.map_bag import BagFrames, read_keyframes
from ..replay.offline import LIVE_DEFAULTS, ReplayOptions, load_values

__all__ = ["LIVE_DEFAULTS", "SkipReason", "bag_fingerprint", "drive_frames", "embeddings",
           "keyframe_frames", "load_params", "open_pipeline"]


def load_params(params: Optional[str], overrides: Dict[str, Any]) -> Dict[str, Any]:
    """change_node parameter values from a YAML file and NAME=VALUE overrides (validated, as replay)."""
    return load_values(ReplayOptions(drive="", out="", params=params, overrides=overrides))


def open_pipeline(values: Dict[str, Any], model: Any = None, log: Callable[[str], None] = print) -> ChangePipeline:
    """The model (the node's loading rules, or a given one) in a ChangePipeline with the parameters (its
    results carry the live view, ``PipelineResult.live_view``: the map needs its RoI features)."""
    if model is None:
        model = load_model(values["model_path"], values["model_config"], values["device"], warn=log).model
    pipe = ChangePipeline(model, P.pipeline_config(values))
    pipe.set_thresholds(**P.threshold_kwargs(values))
    return pipe


def embeddings(view: Any) -> np.ndarray:
    """(N, C) unit appearance embeddings (the attended RoI features) of an EncodedView."""
    a = view.graph.appearance if view.graph.appearance is not None else view.graph.node_feat
    a = a.detach().cpu().numpy().astype(np.float64)
    return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)


def change_distances(model: Any, kv: Any, ki: List[int], lv: Any, li: List[int]) -> np.ndarray:
    """The change net's score for keyframe objects ki[k] vs live objects li[k] (one batch): what the
    model's ``change_threshold`` is compared with (``cfg.change_score``: a distance, or a calibrated
    probability for the shipped model)."""
    return change_scorer(model)(view_features(kv), ki, view_features(lv), li)


def view_features(view: Any) -> Tuple[Any, Any, Any]:
    """What the change head compares of an EncodedView's objects: (RoI features, pixel patches or None,
    boxes (N, 4): the change combiner's box features)."""
    return view.O, getattr(view, "pixels", None), getattr(view, "boxes", None)


@dataclass
class ChangeScorer:
    """The model's change net and the score its threshold is compared with (``cfg.change_score``);
    picklable, so ``objcd fleet``'s writer scores pairs from its workers' features the same way."""

    net: Any
    kind: str

    def __call__(self, kf: Tuple[Any, ...], ki: List[int], live: Tuple[Any, ...], li: List[int]) -> np.ndarray:
        import torch

        from ..model.change_net import score_pairs

        if not ki:
            return np.zeros(0)

        def t(x: Any) -> Any:  # arrays from Ray's object store are read-only: a writable copy (same values)
            if x is None or torch.is_tensor(x):
                return x
            return torch.from_numpy(np.require(x, requirements=["W"]))

        out = score_pairs(self.net, self.kind, tuple(t(x) for x in kf), ki, tuple(t(x) for x in live), li)
        return out.detach().cpu().numpy().astype(np.float64)


def change_scorer(model: Any) -> ChangeScorer:
    """The ``ChangeScorer`` of a model."""
    return ChangeScorer(model.change_net, str(model.cfg.change_score))


def keyframe_frames(path: str, values: Dict[str, Any], external: bool
                    ) -> Iterator[Tuple[Optional[Frame], Optional[Exception]]]:
    """Map keyframes of a bag (image + camera_info + pose [+ detections]) paired by stamp."""
    tol = int(round(float(values["sync_tolerance_s"]) * 1e9))
    for item in read_keyframes(path, values["map_image_topic"], values["map_camera_info_topic"],
                               values["map_pose_topic"], values["map_detections_topic"] if external else "", tol,
                               max_pixels=int(values["max_image_pixels"]),
                               max_chunk_bytes=int(values["max_chunk_bytes"])):
        yield (item, None) if isinstance(item, Frame) else (None, item)


def drive_frames(path: str, values: Dict[str, Any], detections_topic: str, problems: List[str]
                 ) -> Tuple[int, Iterator[Tuple[int, Any]]]:
    """(image count, iterator of (stamp_ns, Frame or (SkipReason, detail))) of a drive bag."""
    image = LIVE_DEFAULTS[0] + ("/compressed" if values["input_transport"] == "compressed" else "")
    tol = int(round(float(values["sync_tolerance_s"]) * 1e9))
    src = BagFrames(path, image, LIVE_DEFAULTS[1] if values["use_camera_info"] else "",
                    LIVE_DEFAULTS[2] if values["use_pose"] else "", detections_topic, tol, problems,
                    required=("detections",) if detections_topic else (), max_pixels=int(values["max_image_pixels"]),
                    max_chunk_bytes=int(values["max_chunk_bytes"]))
    return src.count, ((ns, fr) for ns, fr, _img in src.frames())


def bag_fingerprint(path: str) -> str:
    """sha256 of a bag's storage files (name-independent: the same drive copied elsewhere is the same drive)."""
    p = Path(path)
    files = sorted(f for f in (p.rglob("*") if p.is_dir() else [p]) if f.is_file() and f.suffix in (".mcap", ".db3"))
    if not files:
        raise ValueError(f"{path}: no .mcap or .db3 file (not a rosbag2 bag)")
    h = hashlib.sha256()
    for f in files:
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()
