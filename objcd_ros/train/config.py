"""Training configuration (``config/train/*.yaml``): one dataclass, unknown keys are errors."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

from .._config import read_yaml_mapping, strict_from_dict

DataSpec = Union[str, Dict[str, Any]]


@dataclass
class TrainConfig:
    """How to train one OBJ-CDNet.

    ``model``: a model config file (relative to the train config's folder or the
    working directory) or a mapping of ModelConfig keys; ``model_overrides`` are
    applied on top. ``classes`` always come from the training dataset.
    ``train_data`` / ``val_data``: a dataset folder in our format, or a mapping of
    ``objcd synth`` settings (pairs, seed, sets, size, town, start, density) that is
    rendered once into ``RUN_DIR/data/{train,val}`` and read from disk after that.
    """

    model: DataSpec = "../model_default.yaml"
    model_overrides: Dict[str, Any] = field(default_factory=dict)
    train_data: DataSpec = field(default_factory=lambda: {"pairs": 64, "seed": 1, "town": 1})
    val_data: Optional[DataSpec] = None
    steps: int = 1000
    batch_size: int = 2
    lr_detector: float = 1e-3  # the paper's Adam learning rates (section 5.1)
    lr_matching: float = 5e-4
    lr_change: float = 5e-3
    warmup_steps: int = 50  # linear LR warm-up from 0
    lr_schedule: str = "constant"  # after the warm-up: "constant", or "cosine" down to lr_min_factor at `steps`
    lr_min_factor: float = 0.05  # cosine only: the LR scale reached at the last step
    detector_warmup_steps: int = 0  # matching / change losses send no gradient into the detector until here
    ramp_steps: int = 0  # ... then their gradient into the detector ramps linearly to 1 over these steps
    grad_clip: float = 10.0  # max global gradient norm (0: off)
    checkpoint_every: int = 200  # steps
    checkpoint_minutes: float = 10.0  # also checkpoint when this much wall time passed
    keep_checkpoints: int = 3
    log_every: int = 10
    val_every: int = 0  # steps between validation losses (0: only at the end)
    val_pairs: int = 16
    max_minutes: float = 0.0  # stop (with a checkpoint) after this much wall time in one invocation (0: off)
    seed: int = 0
    threads: int = 1
    workers: int = 0  # DataLoader worker processes
    train_detector: bool = True  # False: the detector is frozen and its losses are off; only object
    # attention, matching and change heads learn (per-method heads on a shared detector)
    calibrate_gate: bool = True  # refit the gate's three scalars on the validation split at the end

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "detector_warmup_steps", "ramp_steps", "val_every", "workers", "val_pairs"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if not 0.0 <= float(self.lr_min_factor) <= 1.0:
            raise ValueError(f"lr_min_factor must be in [0, 1], got {self.lr_min_factor}")
        if self.keep_checkpoints < 1:
            raise ValueError("keep_checkpoints must be >= 1")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        return strict_from_dict(cls, d, "train config")

    @classmethod
    def from_file(cls, path: Union[str, Path]) -> "TrainConfig":
        path = Path(path)
        data = read_yaml_mapping(path, "train config")
        cfg = cls.from_dict(data)
        if isinstance(cfg.model, str):  # resolve relative to the config file first
            p = Path(cfg.model)
            if not p.is_absolute() and (path.parent / p).is_file():
                cfg.model = str((path.parent / p).resolve())
        for key in ("train_data", "val_data"):
            v = getattr(cfg, key)
            if isinstance(v, str) and not Path(v).is_absolute() and (path.parent / v).is_dir():
                setattr(cfg, key, str((path.parent / v).resolve()))
        return cfg

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    def model_config(self, classes):
        """The ModelConfig of this run, with the dataset's classes."""
        from ..model.config import ModelConfig

        if isinstance(self.model, str):
            base = ModelConfig.from_file(self.model).to_dict()
        else:
            base = ModelConfig.from_dict(self.model).to_dict()
        base.update(self.model_overrides)
        base["classes"] = list(classes)
        return ModelConfig.from_dict(base)
