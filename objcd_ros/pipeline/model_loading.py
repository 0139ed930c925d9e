"""Build the model the node and replay run: a weights file, the shipped default, or
(while no model is shipped) a seeded, untrained one from config/model_default.yaml."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

SEED = 0


@dataclass
class LoadedModel:
    model: Any
    source: str  # what was loaded, for logs and diagnostics
    trained: bool  # False for the seeded stand-in (results are structure only, never accuracy)


def default_config_path() -> Path:
    """config/model_default.yaml of the source tree, else of the installed package share."""
    here = Path(__file__).resolve().parents[2] / "config" / "model_default.yaml"
    if here.is_file():
        return here
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("objcd_ros")) / "config" / "model_default.yaml"


def load_model(path: str = "", config: str = "", device: str = "cpu",
               warn: Callable[[str], None] = print, models_dir: Optional[str] = None) -> LoadedModel:
    """``path`` empty: ``objcd_ros.model.load_default(models_dir)`` when the package ships one
    (``models_dir``: another folder than the package's, e.g. an empty one in tests), else
    a model built from the default config with ``torch.manual_seed(SEED)`` (``warn`` says
    so loudly). The model is returned as its file says (a matching method or thresholds
    of a run go to ``ChangePipeline.set_thresholds``, never into the model). A model trained
    on synthetic data is loaded with its domain note said through ``warn``."""
    import torch

    from .. import model as M

    if path:
        model = M.load(path, config or None)
        loaded = LoadedModel(model, f"weights {path}", True)
    else:
        load_default: Optional[Callable[[], Any]] = getattr(M, "load_default", None)
        model = None
        if load_default is not None:
            try:
                model = load_default(models_dir)
            except FileNotFoundError:
                model = None
        if model is not None:
            loaded = LoadedModel(model, "the shipped default model", True)
        else:
            cfg_path = Path(config) if config else default_config_path()
            torch.manual_seed(SEED)
            model = M.OBJCDNet(M.ModelConfig.from_file(cfg_path), load_pretrained=False)
            loaded = LoadedModel(model, f"UNTRAINED model from {cfg_path} (seed {SEED})", False)
            warn(f"no shipped model exists yet: running an UNTRAINED model built from {cfg_path} with seed "
                 f"{SEED}; its detections and changes are meaningless (wiring only). Set model_path.")
    note = M.domain_note(loaded.model.cfg)
    if note:
        loaded.source += f" (trained on {loaded.model.cfg.training_data})"
        warn(f"model: {note}")
    loaded.model.to(device).eval()
    return loaded
