"""Save / load OBJ-CDNet weights: safetensors (tensors) + a YAML config beside it.

``save(model, "run/model.safetensors")`` writes ``run/model.safetensors`` and
``run/model.yaml``; the config is also embedded in the safetensors metadata, so a
weights file paired with the wrong config is detected. No pickle anywhere.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Union

import torch

from .config import ModelConfig
from .objcdnet import OBJCDNet

FORMAT = "objcd_ros.objcdnet"
FORMAT_VERSION = "2"  # 2: match gate, unit-length change features


class WeightsError(ValueError):
    """A weights file that cannot be used with its config (the message names the problem)."""


def config_path_for(weights: Union[str, Path]) -> Path:
    return Path(weights).with_suffix(".yaml")


def save(model: OBJCDNet, path: Union[str, Path]) -> Path:
    """Write the weights (safetensors) and the config (YAML); returns the weights path."""
    import yaml
    from safetensors.torch import save_file

    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"weights file must end in .safetensors: {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": model.cfg.to_json()}
    save_file(state, str(path), metadata=meta)
    path.chmod(0o644)  # safetensors writes 0600; installed package data must be readable by everyone
    config_path_for(path).write_text(yaml.safe_dump(model.cfg.to_dict(), sort_keys=False))
    return path


def load(path: Union[str, Path], config: Optional[Union[str, Path, ModelConfig]] = None,
         map_location: str = "cpu") -> OBJCDNet:
    """Rebuild the model from ``path`` and its config (default: the .yaml beside it)."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    if isinstance(config, ModelConfig):
        cfg = config
    else:
        cpath = Path(config) if config is not None else config_path_for(path)
        cfg = ModelConfig.from_file(cpath)
    try:
        with safe_open(str(path), framework="pt", device=map_location) as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise WeightsError(f"{path} is not a readable safetensors file ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise WeightsError(f"{path} is not an OBJ-CDNet weights file (format {meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise WeightsError(f"{path} has weights format version {meta.get('format_version')!r}, "
                           f"this code reads {FORMAT_VERSION}")
    try:
        saved = json.loads(meta.get("config", "{}"))
    except json.JSONDecodeError as exc:
        raise WeightsError(f"{path}: embedded config is not JSON ({exc})") from exc
    # settings that change the architecture must agree; thresholds etc. may be tuned
    arch = ("classes", "backbone", "segnet", "tiny_channels", "tiny_fpn_channels", "change_hidden",
            "normalization", "change_head", "change_dim", "change_pixels", "change_pixel_size",
            "change_features", "change_combiner")
    cur = cfg.to_dict()
    diff = [k for k in arch if k in saved and saved[k] != cur[k]]
    if diff:
        raise WeightsError(f"{path} was trained with a different config: "
                           + ", ".join(f"{k}={saved[k]!r} (config says {cur[k]!r})" for k in diff))
    model = OBJCDNet(cfg, load_pretrained=False)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise WeightsError(f"{path} does not fit the model: missing {missing[:5]}"
                           f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
                           f"{'...' if len(unexpected) > 5 else ''}")
    bad = [f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in own.items() if state[k].shape != v.shape]
    if bad:
        raise WeightsError(f"{path}: tensor shapes differ from the model: {bad[:5]}")
    model.load_state_dict(state, strict=True)
    return model.eval()
