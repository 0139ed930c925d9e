"""Model configuration: one dataclass, read from / written to YAML or JSON dicts."""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Union

from .._config import read_yaml_mapping, strict_from_dict

BACKBONES = ("tiny", "resnet18", "resnet50", "resnet101", "mobilenet_v3_large", "mobilenet_v2_imagenet")
#: matching method -> (uses the epipolar term, uses graph matching)
METHODS = {
    "nn": (False, False),
    "enn": (True, False),
    "gmn": (False, True),
    "egmnet_fc": (True, True),
    "egmnet_dt": (True, True),
}
NORMALIZATIONS = ("none", "sinkhorn_dustbin")
FEATURE_NORMS = ("l2", "none")
#: what gamma thresholds: the calibrated gate probability, min(row, col softmax of tau*S), or S
CONFIDENCES = ("gate", "softmax", "raw")
#: whose box normalises the epipolar residual in D: box j (the paper's text) or box i (image 0's box)
EPIPOLAR_NORMS = ("box_j", "box_i")
POSITION_PRIORS = ("none", "homography")
CHANGE_HEADS = ("paper", "projection")
CHANGE_SCORES = ("distance", "probability")
#: the projection head's probability: its own calibration, or the logistic change combiner
CHANGE_COMBINERS = ("none", "logistic")


@dataclass
class ModelConfig:
    """Everything needed to rebuild an OBJ-CDNet; paper values are the defaults (section 5.1)."""

    classes: List[str] = field(default_factory=lambda: ["object"])  # category names, label i = classes[i]
    backbone: str = "tiny"  # see BACKBONES; the paper uses resnet101
    segnet: bool = False  # OBJ-CDSegNet: Mask R-CNN mask branch replaces the object attention
    min_size: int = 360  # detector input resize (torchvision GeneralizedRCNNTransform)
    max_size: int = 640
    score_threshold: float = 0.5  # detections kept at inference
    detections_per_image: int = 50
    # IoU above which a detection is dropped for a higher-scoring one of ANOTHER class (one object,
    # one box: a duplicate would be reported as an appeared object); 0 = off (torchvision: per class)
    class_agnostic_nms: float = 0.0
    proposals: int = 300  # RPN proposals kept at inference (torchvision: 1000; the tiny model uses 100)
    # the CPU-sized detectors (tiny, mobilenet_v2_imagenet) at inference: RPN proposals kept per level
    # before NMS and per image after it (0: their defaults 300 / 100; issue 16: more proposals find
    # the small objects the 100 missed)
    rpn_pre_nms_test: int = 0
    rpn_post_nms_test: int = 0
    tiny_channels: List[int] = field(default_factory=lambda: [16, 32, 64, 96, 128])
    tiny_fpn_channels: int = 64
    method: str = "egmnet_dt"  # nn | enn | gmn | egmnet_fc | egmnet_dt
    # epipolar weight spread: mu_D = 2 (sec. 5.1) or "std" of D (sec. 3.4). Default 2: it is the
    # value the experiments state, and "std" lets one far-off detection loosen the constraint for all.
    mu: Union[float, str] = 2.0
    # spread of the epipolar weight in the node affinity Mp only (0 = mu); the gate and the position
    # prior keep mu. Issue 16: D of true pairs has median 0.02 box sizes, of wrong candidates 0.37, so at
    # mu 2 (W >= 0.98 up to D = 0.4) the epipolar term hardly damped anything in Mp
    affinity_mu: float = 0.0
    # the pairs of the graph-matching methods (gmn, egmnet_*) are the mutual argmax of
    # log S + assignment_node_weight * log(Mp / max Mp) + assignment_gate_weight * gate logit
    # (0, 0 = the paper: of S); nn / enn are the mutual argmax of Mp either way
    assignment_node_weight: float = 0.0
    assignment_gate_weight: float = 0.0
    feature_norm: str = "l2"  # node / edge features before the affinities: "l2" | "none" (literal)
    edge_balance: bool = True  # scale Me by n m / (p q) so node and edge terms weigh alike
    power_iterations: int = 50
    tau: float = 50.0  # softmax temperature of L_gm (sec. 5.1)
    gamma: float = 0.5  # matching confidence threshold
    # what gamma thresholds: "gate" = p_ij = sigmoid(w_a cos + w_e log W + b), an absolute,
    # calibrated probability (ours) | "softmax" min(R12, R21) of tau*S | "raw" S (both relative)
    confidence: str = "gate"
    gate_negatives: int = 3  # wrong candidates per matched object used as gate negatives (top-k)
    # position prior beyond the paper: "homography" uses H = K1 R K0^-1 (given with the pair) when the
    # baseline is at most homography_max_baseline metres, with a learned weight; "none" = the paper
    position_prior: str = "none"
    homography_max_baseline: float = 0.5
    epipolar_norm: str = "box_j"  # D normalised by box j's size (paper's text) | "box_i" (residual in image 0)
    normalization: str = "none"  # "none" (paper) | "sinkhorn_dustbin" (our extension)
    sinkhorn_iterations: int = 20
    sinkhorn_threshold: float = 0.5  # replaces gamma with the dustbin extension
    train_box_jitter: float = 0.0  # training graphs: gt boxes jittered by N(0, this * box size) (ours)
    train_false_positives: float = 0.0  # training graphs: Poisson mean of random unmatched boxes per view
    change_hidden: int = 64
    # change head: "paper" (attention + distance on the frozen RoI features) | "projection" (ours,
    # issue 16: a learned projection, optionally the object's pixels, and a calibrated probability)
    change_head: str = "paper"
    change_dim: int = 128  # projection head: width of the learned projection
    change_pixels: bool = False  # projection head: also embed the object's RoIAligned pixels
    change_pixel_size: int = 16  # side of those pixel patches
    # projection head: its probability from the distance d ("distance") or from an MLP on the
    # difference and product of the two embedded vectors ("difference")
    change_features: str = "distance"
    # projection head: its probability from the head alone ("none": sigmoid(w_d d + b_d)) or from a
    # logistic regression over d, the boxes and the pixel patches ("logistic": model/change_combiner.py)
    change_combiner: str = "none"
    # what change_threshold compares with: "distance" d in [0, 4] | "probability" (projection head)
    change_score: str = "distance"
    change_threshold: float = 0.05  # changed when the change score (d, or p) > this
    margin: float = 0.1  # contrastive margin tau_m
    mask_threshold: float = 0.5  # of the max-normalised per-object mask
    # what the weights were trained on, shown where a user meets the model (node start-up, detect-changes);
    # a value starting with "synthetic" adds the domain note of model.shipped.domain_note
    training_data: str = ""

    def __post_init__(self) -> None:
        self.classes = [str(c) for c in self.classes]
        self.tiny_channels = [int(c) for c in self.tiny_channels]
        if not self.classes or len(set(self.classes)) != len(self.classes):
            raise ValueError(f"classes must be a non-empty list of distinct names, got {self.classes}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {sorted(METHODS)}, got {self.method!r}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        if self.feature_norm not in FEATURE_NORMS:
            raise ValueError(f"feature_norm must be one of {FEATURE_NORMS}, got {self.feature_norm!r}")
        if self.confidence not in CONFIDENCES:
            raise ValueError(f"confidence must be one of {CONFIDENCES}, got {self.confidence!r}")
        if self.position_prior not in POSITION_PRIORS:
            raise ValueError(f"position_prior must be one of {POSITION_PRIORS}, got {self.position_prior!r}")
        if self.epipolar_norm not in EPIPOLAR_NORMS:
            raise ValueError(f"epipolar_norm must be one of {EPIPOLAR_NORMS}, got {self.epipolar_norm!r}")
        if isinstance(self.mu, str):
            if self.mu != "std":
                raise ValueError(f"mu must be a positive number or 'std', got {self.mu!r}")
        elif not float(self.mu) > 0:
            raise ValueError(f"mu must be positive, got {self.mu}")
        for name in ("affinity_mu", "assignment_node_weight", "assignment_gate_weight"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and 0.0 <= v <= 100.0):
                raise ValueError(f"{name} must be in [0, 100] (0 = off / mu), got {getattr(self, name)}")
        for name in ("score_threshold", "gamma", "sinkhorn_threshold", "mask_threshold"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.change_head not in CHANGE_HEADS:
            raise ValueError(f"change_head must be one of {CHANGE_HEADS}, got {self.change_head!r}")
        if self.change_features not in ("distance", "difference"):
            raise ValueError(f"change_features must be 'distance' or 'difference', got {self.change_features!r}")
        if self.change_combiner not in CHANGE_COMBINERS:
            raise ValueError(f"change_combiner must be one of {CHANGE_COMBINERS}, got {self.change_combiner!r}")
        if self.change_combiner != "none" and not (self.change_head == "projection" and self.change_pixels):
            raise ValueError("change_combiner: logistic needs change_head: projection with change_pixels: true")
        if not 4 <= int(self.change_pixel_size) <= 64:
            raise ValueError(f"change_pixel_size must be 4-64 pixels, got {self.change_pixel_size}")
        if self.change_score not in CHANGE_SCORES:
            raise ValueError(f"change_score must be one of {CHANGE_SCORES}, got {self.change_score!r}")
        if self.change_score == "probability" and self.change_head == "paper":
            raise ValueError("change_score: probability needs change_head: projection (the paper's head has no "
                             "calibrated output)")
        if self.change_score == "probability" and not float(self.change_threshold) <= 1.0:
            raise ValueError(f"change_threshold is a probability with change_score: probability, got "
                             f"{self.change_threshold}")
        if not float(self.change_threshold) >= 0.0:
            raise ValueError(f"change_threshold must be >= 0, got {self.change_threshold}")
        if int(self.detections_per_image) < 1:
            raise ValueError(f"detections_per_image must be >= 1, got {self.detections_per_image}")
        for name in ("rpn_pre_nms_test", "rpn_post_nms_test"):
            if not 0 <= int(getattr(self, name)) <= 10000:  # a cap: each proposal costs a box-head pass
                raise ValueError(f"{name} must be in [0, 10000] (0: the default), got {getattr(self, name)}")
        if not 0.0 <= float(self.class_agnostic_nms) <= 1.0:
            raise ValueError(f"class_agnostic_nms must be an IoU in [0, 1] (0 = off), got {self.class_agnostic_nms}")
        if len(self.tiny_channels) != 5:
            raise ValueError(f"tiny_channels needs 5 stage widths, got {self.tiny_channels}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """Build from a mapping; unknown keys are an error naming them."""
        return strict_from_dict(cls, d, "model config")

    @classmethod
    def from_file(cls, path: Union[str, Path]) -> "ModelConfig":
        """Read a YAML or JSON file (a top-level ``model:`` section is accepted too)."""
        path = Path(path)
        data = read_yaml_mapping(path, "model config")
        if "model" in data and isinstance(data["model"], dict):
            data = data["model"]
        return cls.from_dict(data)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @property
    def graph_kind(self) -> str:
        """Object graph of the method: full for EGMNet (FC), Delaunay otherwise."""
        return "full" if self.method == "egmnet_fc" else "delaunay"
