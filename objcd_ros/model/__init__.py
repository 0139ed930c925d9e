"""OBJ-CDNet with EGMNet (PyTorch, no rclpy).

Parts, one file each: ``detector`` (+ ``backbones``), ``attention``, ``graphs``,
``affinity``, ``spectral`` (factorized power iteration), ``sinkhorn`` (dustbin
extension), ``matching`` (EGMNet and baselines), ``change_net``, ``losses``,
``masks``; composed in ``objcdnet.OBJCDNet``; ``weights`` saves / loads.
"""
from .config import BACKBONES, ModelConfig
from .matching import METHODS, GraphMatcher, ObjectGraph, mutual_matches
from .objcdnet import OBJCDNet, EncodedView, image_to_tensor
from .result import ChangeResult, Detections, ObjectChange
from .status import ChangeStatus
from .weights import WeightsError, load, save

__all__ = ["BACKBONES", "ChangeResult", "ChangeStatus", "Detections", "EncodedView", "GraphMatcher",
           "METHODS", "ModelConfig", "OBJCDNet", "ObjectChange", "ObjectGraph", "WeightsError",
           "image_to_tensor", "load", "mutual_matches", "save"]
