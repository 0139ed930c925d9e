"""OBJ-CDNet with EGMNet (PyTorch, no rclpy).

Parts, one file each: ``detector`` (+ ``backbones``), ``attention``, ``graphs``,
``affinity``, ``spectral`` (factorized power iteration), ``sinkhorn`` (dustbin
extension), ``matching`` (EGMNet and baselines), ``change_net``, ``losses``,
``masks``; composed in ``objcdnet.OBJCDNet``; ``weights`` saves / loads;
``shipped.load_default()`` loads the trained model installed with the package.
Names are imported on first use, so ``objcd --help`` does not load torchvision.
"""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    "BACKBONES": "config", "ModelConfig": "config", "METHODS": "matching", "InferenceSettings": "settings",
    "GraphMatcher": "matching", "ObjectGraph": "matching", "mutual_matches": "matching",
    "OBJCDNet": "objcdnet", "EncodedView": "objcdnet", "image_to_tensor": "objcdnet",
    "ChangeResult": "result", "Detections": "result", "ObjectChange": "result",
    "ChangeStatus": "status", "WeightsError": "weights", "load": "weights", "save": "weights",
    "load_default": "shipped", "default_weights_path": "shipped", "domain_note": "shipped",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
