"""Training checkpoints (safetensors, no pickle): model, Adam state, step, RNG state.

``checkpoint-0001200.safetensors`` holds ``model.*`` tensors, ``optim.<param>.<key>``
Adam moments and steps, and ``rng.torch``; the metadata holds the step, the
optimizer's param groups, the model config and the train config (JSON).
``RUN_DIR/latest`` names the newest checkpoint. ``export_model`` turns a checkpoint
into the shipped ``NAME.safetensors`` + ``NAME.yaml`` pair of ``objcd_ros.model.weights``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import torch

FORMAT = "objcd_ros.checkpoint"
LATEST = "latest"


def checkpoint_name(step: int) -> str:
    return f"checkpoint-{step:07d}.safetensors"


def save_checkpoint(run_dir: Path, model, optimizer: torch.optim.Optimizer, step: int,
                    train_cfg: Dict[str, Any], extra: Optional[Dict[str, Any]] = None, keep: int = 3) -> Path:
    """Write a checkpoint atomically, point ``latest`` at it and prune old ones."""
    from safetensors.torch import save_file

    run_dir = Path(run_dir)
    tensors = {f"model.{k}": v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    osd = optimizer.state_dict()
    for idx, st in osd["state"].items():
        for key, val in st.items():
            t = val if torch.is_tensor(val) else torch.tensor(val)
            tensors[f"optim.{idx}.{key}"] = t.detach().cpu().contiguous().clone()
    tensors["rng.torch"] = torch.get_rng_state().clone()
    meta = {"format": FORMAT, "step": str(step), "param_groups": json.dumps(osd["param_groups"]),
            "model_config": model.cfg.to_json(), "train_config": json.dumps(train_cfg, default=str),
            "extra": json.dumps(extra or {})}
    path = run_dir / checkpoint_name(step)
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)
    (run_dir / (LATEST + ".tmp")).write_text(path.name + "\n")
    os.replace(run_dir / (LATEST + ".tmp"), run_dir / LATEST)
    old = sorted(run_dir.glob("checkpoint-*.safetensors"))[:-keep]
    for p in old:
        p.unlink(missing_ok=True)
    return path


def latest_checkpoint(run_dir: Path) -> Optional[Path]:
    """The checkpoint ``latest`` names (or the newest file), None when there is none."""
    run_dir = Path(run_dir)
    pointer = run_dir / LATEST
    if pointer.is_file():
        p = run_dir / pointer.read_text().strip()
        if p.is_file():
            return p
    found = sorted(run_dir.glob("checkpoint-*.safetensors"))
    return found[-1] if found else None


def read_checkpoint(path: Union[str, Path]) -> Tuple[Dict[str, torch.Tensor], Dict[str, str]]:
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise FileNotFoundError(f"no checkpoint in {path}")
        path = found
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{path} is not a readable safetensors file ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a training checkpoint (format {meta.get('format')!r})")
    return tensors, meta


def model_from_checkpoint(path: Union[str, Path]):
    """(OBJCDNet with the checkpoint's weights, tensors, metadata)."""
    from ..model.config import ModelConfig
    from ..model.objcdnet import OBJCDNet

    tensors, meta = read_checkpoint(path)
    cfg = ModelConfig.from_dict(json.loads(meta["model_config"]))
    model = OBJCDNet(cfg, load_pretrained=False)
    state = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    _load_state(model, state, path)
    return model, tensors, meta


def _load_state(model, state: Dict[str, torch.Tensor], path) -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise ValueError(f"checkpoint {path} does not fit this code's model: "
                         f"{' '.join(line.strip() for line in first[1:3])}") from exc


def checkpoint_train_config(path: Union[str, Path]) -> Dict[str, Any]:
    """The training config a checkpoint was written with (its metadata only; no tensors read)."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return json.loads((f.metadata() or {}).get("train_config", "{}"))


def load_checkpoint(path: Union[str, Path], model, optimizer: torch.optim.Optimizer) -> int:
    """Restore model, optimizer and torch RNG state in place; returns the step."""
    tensors, meta = read_checkpoint(path)
    state = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    _load_state(model, state, path)
    groups = json.loads(meta["param_groups"])
    ostate: Dict[int, Dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, key = k.split(".", 2)
            ostate.setdefault(int(idx), {})[key] = v
    optimizer.load_state_dict({"state": ostate, "param_groups": groups})
    torch.set_rng_state(tensors["rng.torch"])
    return int(meta["step"])


def export_model(checkpoint: Union[str, Path], out: Union[str, Path], name: str = "default") -> Path:
    """Checkpoint (file or run folder) -> ``OUT/NAME.safetensors`` + ``OUT/NAME.yaml``."""
    from ..model.weights import save

    model, _, meta = model_from_checkpoint(checkpoint)
    out = Path(out)
    if out.suffix == ".safetensors":
        return save(model, out)
    return save(model.eval(), out / f"{name}.safetensors")
