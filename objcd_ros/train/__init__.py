"""Training and evaluation of OBJ-CDNet: ``objcd train``, ``objcd eval``, ``objcd tune``,
``objcd export-model``.

``config`` (TrainConfig from YAML), ``data`` (datasets on disk -> DataLoader),
``checkpoint`` (safetensors checkpoints with optimizer state, exact resume),
``loop`` (the training loop), ``metrics`` (AP50, box assignment, mask IoU,
change P/R/F1), ``evaluate`` (per viewpoint set), ``report`` (results.md / .csv /
PNG plot), ``tune`` (inference thresholds by k-fold cross-validation), ``commands``
(the CLI). Names are imported on first use.
"""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {"TrainConfig": "config", "train": "loop", "evaluate": "evaluate", "export_model": "checkpoint",
            "load_checkpoint": "checkpoint", "save_checkpoint": "checkpoint"}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
