"""The shipped default model: ``objcd_ros/models/default.safetensors`` + ``default.yaml``.

Installed as package data (setup.py ``package_data``, so pip wheels and colcon
installs carry it). ``load_default()`` raises FileNotFoundError naming the
missing file; it never falls back to an untrained network.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
DEFAULT_NAME = "default"


def default_weights_path(models_dir: Optional[Union[str, Path]] = None) -> Path:
    """Where the shipped default weights live (they may be missing in a source tree)."""
    return Path(models_dir or MODELS_DIR) / f"{DEFAULT_NAME}.safetensors"


def load_default(models_dir: Optional[Union[str, Path]] = None, map_location: str = "cpu"):
    """The shipped trained OBJ-CDNet (eval mode).

    Raises FileNotFoundError when the package carries no default model: export one
    with ``objcd export-model RUN_DIR --out objcd_ros/models/``.
    """
    from .weights import config_path_for, load

    path = default_weights_path(models_dir)
    if not path.is_file() or not config_path_for(path).is_file():
        missing = path if not path.is_file() else config_path_for(path)
        raise FileNotFoundError(f"no shipped default model: {missing} is missing (export one with "
                                f"`objcd export-model RUN_DIR --out {path.parent}/`)")
    return load(path, map_location=map_location)


DOMAIN_NOTE = ("this model was trained on synthetic street scenes only ({data}); on real camera images it misses "
               "objects and invents others (a loudspeaker read as a traffic sign). For real images give it the "
               "boxes of a detector trained on real data (the node's and replay's detection_source: external), or "
               "train it on your own annotated pairs (objcd train); see docs/domain.md")


def domain_note(cfg) -> str:
    """The warning a user of a model trained on synthetic data must see ("" for other models)."""
    data = str(getattr(cfg, "training_data", "") or "")
    return DOMAIN_NOTE.format(data=data) if data.lower().startswith("synthetic") else ""
