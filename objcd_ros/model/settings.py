"""The inference settings a caller may choose per call (thresholds, matching method),
so that several users of one model never change its configuration.

``InferenceSettings.of(cfg)`` are the model file's own values; ``OBJCDNet.encode`` and
``OBJCDNet.infer`` take ``settings=`` (None = the model's own). Frozen: change with
``dataclasses.replace`` (validated).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Dict, Union

from .config import METHODS


@dataclass(frozen=True)
class InferenceSettings:
    gamma: float  # matched when the confidence exceeds this
    sinkhorn_threshold: float  # replaces gamma with the dustbin extension (normalization: sinkhorn_dustbin)
    change_threshold: float  # a matched pair is CHANGED when its change distance exceeds this
    score_threshold: float  # detector: detections kept when their score exceeds this
    max_objects: int  # detector: detections kept per image (highest scores)
    mu: Union[float, str]  # epipolar weight spread in box sizes, or "std"
    method: str  # matching method (``config.METHODS``)

    def __post_init__(self) -> None:
        for name in ("gamma", "sinkhorn_threshold", "change_threshold", "score_threshold"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if isinstance(self.max_objects, bool) or not isinstance(self.max_objects, int) or self.max_objects < 1:
            raise ValueError(f"max_objects must be a positive integer, got {self.max_objects!r}")
        if self.mu != "std" and (isinstance(self.mu, bool) or not isinstance(self.mu, (int, float))
                                 or not self.mu > 0 or not math.isfinite(self.mu)):
            raise ValueError(f"mu must be a positive number or 'std', got {self.mu!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {sorted(METHODS)}, got {self.method!r}")

    @classmethod
    def of(cls, cfg: Any) -> "InferenceSettings":
        """The values a ``ModelConfig`` (the model file) says."""
        return cls(gamma=float(cfg.gamma), sinkhorn_threshold=float(cfg.sinkhorn_threshold),
                   change_threshold=float(cfg.change_threshold),
                   score_threshold=float(cfg.score_threshold), max_objects=int(cfg.detections_per_image),
                   mu=cfg.mu, method=str(cfg.method))

    def as_dict(self) -> Dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


__all__ = ["InferenceSettings"]
