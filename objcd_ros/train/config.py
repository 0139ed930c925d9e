"""Training configuration (``config/train/*.yaml``): one dataclass, unknown keys are errors."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Union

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
    rendered once into ``RUN_DIR/data/{train,val}`` and read from disk after that;
    ``train_data`` may also be a list of them (concatenated, e.g. two image sizes).
    ``train_min_sizes`` / ``train_max_size``: multi-scale training, each training image
    resized to a random short side of the list (torchvision's transform); the model's own
    ``min_size`` / ``max_size`` still decide inference and the exported config.
    ``trainable``: parameter-name prefixes (e.g. ``detector.rcnn.rpn``); when given, only
    those parameters learn (e.g. the detector's heads on frozen features, so the matching
    and change features for given boxes stay exactly those of the starting weights).
    """

    model: DataSpec = "../model_default.yaml"
    model_overrides: Dict[str, Any] = field(default_factory=dict)
    train_data: Union[DataSpec, List[DataSpec]] = field(default_factory=lambda: {"pairs": 64, "seed": 1, "town": 1})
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
    train_min_sizes: List[int] = field(default_factory=list)  # multi-scale training short sides (empty: off)
    train_max_size: int = 0  # multi-scale training long-side cap (0: the model's max_size)
    trainable: List[str] = field(default_factory=list)  # parameter-name prefixes that learn (empty: all)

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
        if any(int(v) < 32 for v in self.train_min_sizes) or int(self.train_max_size) < 0:
            raise ValueError(f"train_min_sizes must be >= 32 and train_max_size >= 0, got "
                             f"{self.train_min_sizes} / {self.train_max_size}")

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
        def resolve(v: Any) -> Any:
            if isinstance(v, str) and not Path(v).is_absolute() and (path.parent / v).is_dir():
                return str((path.parent / v).resolve())
            return v

        cfg.train_data = [resolve(v) for v in cfg.train_data] if isinstance(cfg.train_data, list) \
            else resolve(cfg.train_data)
        cfg.val_data = resolve(cfg.val_data)
        return cfg

    def train_specs(self) -> List[DataSpec]:
        """``train_data`` as a list of dataset specs."""
        return list(self.train_data) if isinstance(self.train_data, list) else [self.train_data]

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
