"""The training loop of ``objcd train``: Adam with the paper's LRs, warm-ups, clipping,
CSV log, progress bar, periodic checkpoints and an exact ``--resume``."""
from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from .checkpoint import checkpoint_train_config, latest_checkpoint, load_checkpoint, save_checkpoint
from .config import TrainConfig
from .data import EpochSampler, PairDataset, collate, prepare_dataset

#: training-config keys that shape the LR / gradient schedule: a resume with other values is warned about
SCHEDULE_KEYS = ("steps", "warmup_steps", "lr_schedule", "lr_min_factor", "lr_detector", "lr_matching", "lr_change",
                 "detector_warmup_steps", "ramp_steps", "batch_size", "train_detector", "trainable",
                 "train_min_sizes", "train_max_size")
LOSS_KEYS = ("loss", "loss_objectness", "loss_rpn_box_reg", "loss_classifier", "loss_box_reg", "loss_mask",
             "loss_gm", "loss_gate", "loss_cd")


def lr_factor(cfg: TrainConfig, step: int) -> float:
    """LR scale at ``step`` (from 0): linear warm-up from 0 to 1 over ``warmup_steps``, then
    1 (``lr_schedule: constant``) or a cosine from 1 to ``lr_min_factor`` at step ``steps - 1``."""
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return 1.0
    span = max(1, cfg.steps - 1 - cfg.warmup_steps)
    t = min(1.0, max(0.0, (step - cfg.warmup_steps) / span))
    return cfg.lr_min_factor + (1.0 - cfg.lr_min_factor) * 0.5 * (1.0 + math.cos(math.pi * t))


def backbone_grad(cfg: TrainConfig, step: int) -> float:
    """Share of the matching / change gradients that reaches the detector at ``step``."""
    if step < cfg.detector_warmup_steps:
        return 0.0
    if cfg.ramp_steps <= 0:
        return 1.0
    return min(1.0, (step - cfg.detector_warmup_steps + 1) / cfg.ramp_steps)


def _freeze_bn(model: torch.nn.Module, frozen_only: bool = False) -> None:
    """BatchNorm layers to eval mode (their statistics stop moving); ``frozen_only``: only
    those whose own parameters do not learn."""
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            if not frozen_only or not any(p.requires_grad for p in m.parameters()):
                m.eval()


@torch.no_grad()
def validation_losses(model, dataset: PairDataset, pairs: int, batch_size: int, seed: int,
                      heads_only: bool = False) -> Dict[str, float]:
    """Mean losses on the first ``pairs`` validation pairs (train-mode heads, BN frozen, RNG untouched);
    ``heads_only``: ``loss`` sums the matching / change losses only, as training with a frozen detector does."""
    was = model.training
    sums: Dict[str, float] = {}
    count = 0
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model.train()
        _freeze_bn(model)
        n = min(pairs, len(dataset))
        for start in range(0, n, batch_size):
            batch = [dataset[i] for i in range(start, min(n, start + batch_size))]
            losses = model(batch, seed=seed + start)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(batch)
            count += len(batch)
    model.train(was)
    out = {k: v / max(count, 1) for k, v in sums.items()}
    if heads_only and out:
        out["loss"] = out["loss_gm"] + out["loss_gate"] + out["loss_cd"]
    return out


class _Log:
    """CSV log (appended on resume) and running means for the progress bar."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fields = ["step", "wall_s", "lr_scale", "backbone_grad", "grad_norm", *LOSS_KEYS]
        new = not path.is_file()
        self.f = open(path, "a", newline="")
        self.w = csv.DictWriter(self.f, self.fields, extrasaction="ignore")
        if new:
            self.w.writeheader()
        self.ema: Dict[str, float] = {}

    def add(self, row: Dict[str, Any]) -> None:
        for k in LOSS_KEYS:
            if k in row and math.isfinite(row[k]):
                self.ema[k] = row[k] if k not in self.ema else 0.9 * self.ema[k] + 0.1 * row[k]

    def write(self, row: Dict[str, Any]) -> None:
        self.w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _init_from(model, path: str) -> None:
    """Copy the weights of an exported model into ``model`` (same architecture required)."""
    from ..model.weights import load as load_weights

    src = load_weights(path)
    try:
        model.load_state_dict(src.state_dict())
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ValueError(f"--init {path}: its architecture differs from the training config's model ({first})") from None


@dataclass
class _Setup:
    """What a training run starts from (fresh or resumed)."""

    model: Any
    mcfg: Any
    opt: Any
    base_lrs: List[float]
    step: int
    checkpoint: Optional[Path]
    ds: Any
    val_ds: Any


def _resume(existing: Path, cfg: TrainConfig, model, opt, base_lrs: List[float]) -> int:
    """Load a checkpoint into model and optimizer (warning when the schedule changed); its step."""
    before = checkpoint_train_config(existing)
    changed = [f"{k} {before[k]!r} -> {getattr(cfg, k)!r}" for k in SCHEDULE_KEYS
               if k in before and before[k] != getattr(cfg, k)]
    if changed:  # allowed (e.g. more steps), but the LR curve then differs from an uninterrupted run
        print(f"warning: resuming {existing.name} with another schedule: {', '.join(changed)}; the run is no "
              f"longer the same as one that was never stopped", file=sys.stderr)
    step = load_checkpoint(existing, model, opt)
    for g, lr in zip(opt.param_groups, base_lrs):
        g["lr"] = lr  # the schedule sets it per step
    return step


def _setup(cfg: TrainConfig, run_dir: Path, resume: bool, init: Optional[str]) -> _Setup:
    """Data, model, optimizer and step of a new or resumed run; writes the run's configs."""
    import yaml

    from ..data.dataset import read_meta
    from ..model.objcdnet import OBJCDNet

    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg.threads))
    existing = latest_checkpoint(run_dir)
    if existing is not None and not resume:
        raise ValueError(f"{run_dir} already has checkpoints ({existing.name}); pass --resume or another --out")
    specs = cfg.train_specs()
    train_roots = [prepare_dataset(spec, run_dir / "data" / ("train" if k == 0 else f"train{k}"))
                   for k, spec in enumerate(specs)]
    val_root = None if cfg.val_data is None else prepare_dataset(cfg.val_data, run_dir / "data" / "val")
    categories = [read_meta(r).get("categories") for r in train_roots]
    if any(c != categories[0] for c in categories[1:]):
        raise ValueError(f"training datasets have different categories: {', '.join(map(str, train_roots))}")
    mcfg = cfg.model_config(categories[0])
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = OBJCDNet(mcfg).train()
    opt = torch.optim.Adam(model.param_groups(cfg.lr_detector, cfg.lr_matching, cfg.lr_change))
    base_lrs = [g["lr"] for g in opt.param_groups]
    step = 0
    if existing is None and init:
        _init_from(model, init)
    if existing is not None:
        step = _resume(existing, cfg, model, opt, base_lrs)
    if not cfg.train_detector:
        if mcfg.segnet:
            raise ValueError("train_detector: false with OBJ-CDSegNet would freeze its attention (the detector's "
                             "mask branch) too; train it with the detector")
        for p in model.detector.parameters():
            p.requires_grad_(False)
    _restrict_trainable(model, cfg.trainable)
    _multi_scale(model, cfg.train_min_sizes or [mcfg.min_size], cfg.train_max_size or mcfg.max_size)
    (run_dir / "train_config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    (run_dir / "model.yaml").write_text(yaml.safe_dump(mcfg.to_dict(), sort_keys=False))
    parts = [PairDataset(r, masks=mcfg.segnet) for r in train_roots]
    ds = parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)
    val_ds = None if val_root is None else PairDataset(val_root, masks=mcfg.segnet)
    return _Setup(model, mcfg, opt, base_lrs, step, existing, ds, val_ds)


def _restrict_trainable(model, prefixes: List[str]) -> None:
    """Only parameters whose name starts with one of ``prefixes`` learn (no prefixes: unchanged)."""
    if not prefixes:
        return
    names = [n for n, _ in model.named_parameters()]
    unused = [x for x in prefixes if not any(n.startswith(x) for n in names)]
    if unused:
        raise ValueError(f"trainable: no parameter name starts with {unused}")
    for n, p in model.named_parameters():
        if not any(n.startswith(x) for x in prefixes):
            p.requires_grad_(False)


def _multi_scale(model, min_sizes: List[int], max_size: int) -> None:
    """Resize each training image to a random short side of ``min_sizes`` (torchvision's
    GeneralizedRCNNTransform draws one per image in train mode, from the global torch RNG)."""
    t = model.detector.rcnn.transform
    t.min_size, t.max_size = tuple(int(v) for v in min_sizes), int(max_size)


def _train_step(cfg: TrainConfig, s: _Setup, batch: Any, step: int, t0: float) -> Dict[str, Any]:
    """One optimizer step at ``step`` (LR schedule, backbone gradient scale, clipping); its log row."""
    model, opt = s.model, s.opt
    f = lr_factor(cfg, step)
    for g, lr in zip(opt.param_groups, s.base_lrs):
        g["lr"] = lr * f
    bg = backbone_grad(cfg, step)
    if not cfg.train_detector:
        _freeze_bn(model.detector)  # frozen means its BatchNorm statistics too
    if cfg.trainable:
        _freeze_bn(model, frozen_only=True)
    opt.zero_grad(set_to_none=True)
    losses = model(batch, backbone_grad=bg, seed=cfg.seed * 1_000_003 + step)
    if not cfg.train_detector:  # a frozen detector: only the heads' losses count
        losses["loss"] = losses["loss_gm"] + losses["loss_gate"] + losses["loss_cd"]
    losses["loss"].backward()
    params = [p for g in opt.param_groups for p in g["params"] if p.grad is not None]
    gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip if cfg.grad_clip > 0 else float("inf"))
    if torch.isfinite(gn):
        opt.step()
    return {"step": step + 1, "wall_s": time.perf_counter() - t0, "lr_scale": f, "backbone_grad": bg,
            "grad_norm": float(gn), **{k: float(v.detach()) for k, v in losses.items()}}


def _finish(cfg: TrainConfig, s: _Setup, run_dir: Path, summary: Dict[str, Any], step: int) -> None:
    """At the end of the schedule: validation losses and (configured) the gate calibration."""
    if step < cfg.steps or s.val_ds is None:
        return
    _multi_scale(s.model, [s.mcfg.min_size], s.mcfg.max_size)  # the gate calibrates at the model's own size
    summary["val"] = validation_losses(s.model, s.val_ds, cfg.val_pairs, cfg.batch_size, cfg.seed,
                                       not cfg.train_detector)
    if cfg.calibrate_gate and s.mcfg.normalization == "none" and s.mcfg.confidence == "gate":
        from .calibrate import calibrate_gate

        idx = np.linspace(0, len(s.val_ds) - 1, min(cfg.val_pairs, len(s.val_ds))).round().astype(int)
        summary["gate_calibration"] = calibrate_gate(s.model, (s.val_ds.ds[int(i)] for i in idx))
        ckpt = save_checkpoint(run_dir, s.model, s.opt, step, cfg.to_dict(),
                               extra={"gate_calibrated": True}, keep=cfg.keep_checkpoints)
        summary["checkpoint"] = str(ckpt)


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True,
          max_steps: Optional[int] = None, init: Optional[str] = None) -> Dict[str, Any]:
    """Train into ``run_dir``; returns a summary (steps, losses, wall time, last checkpoint).

    ``max_steps`` stops after that many steps of this invocation (tests of --resume).
    ``init``: model weights (.safetensors of ``objcd export-model``, e.g. the shipped
    model) a NEW run starts from (step 0, fresh optimizer); ignored when resuming.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir)
    s = _setup(cfg, run_dir, resume, init)
    step = s.step
    loader = torch.utils.data.DataLoader(s.ds, batch_size=cfg.batch_size, collate_fn=collate,
                                         sampler=EpochSampler(len(s.ds), cfg.seed, step * cfg.batch_size),
                                         num_workers=cfg.workers,
                                         generator=torch.Generator().manual_seed(cfg.seed))  # not the global RNG
    log = _Log(run_dir / "log.csv")
    first_losses: List[float] = []
    t0 = time.perf_counter()
    last_ckpt_time = t0
    end = cfg.steps if max_steps is None else min(cfg.steps, step + max_steps)
    ckpt = s.checkpoint
    bar = tqdm(total=cfg.steps, initial=step, unit="step", disable=not progress, file=sys.stderr,
               dynamic_ncols=True, mininterval=5.0)
    it = iter(loader)
    try:
        while step < end:
            row = _train_step(cfg, s, next(it), step, t0)
            step += 1
            log.add(row)
            if len(first_losses) < 10:
                first_losses.append(row["loss"])
            if step % cfg.log_every == 0 or step == end:
                log.write(row)
            bar.update(1)
            bar.set_postfix({k.replace("loss_", ""): f"{v:.3f}" for k, v in log.ema.items()
                             if k in ("loss", "loss_classifier", "loss_gm", "loss_gate", "loss_cd")}, refresh=False)
            if s.val_ds is not None and cfg.val_every and step % cfg.val_every == 0:
                v = validation_losses(s.model, s.val_ds, cfg.val_pairs, cfg.batch_size, cfg.seed,
                                      not cfg.train_detector)
                log.write({"step": step, "wall_s": time.perf_counter() - t0, "lr_scale": "val", **v})
            now = time.perf_counter()
            if cfg.max_minutes > 0 and now - t0 >= 60 * cfg.max_minutes:
                end = step  # wall-time budget spent: checkpoint and stop
            if step % cfg.checkpoint_every == 0 or now - last_ckpt_time >= 60 * cfg.checkpoint_minutes or step == end:
                ckpt = save_checkpoint(run_dir, s.model, s.opt, step, cfg.to_dict(), keep=cfg.keep_checkpoints)
                last_ckpt_time = now
    finally:
        bar.close()
        log.close()
    summary: Dict[str, Any] = {"run_dir": str(run_dir), "step": step, "steps": cfg.steps,
                               "wall_s": time.perf_counter() - t0, "checkpoint": None if ckpt is None else str(ckpt),
                               "first_loss": float(np.mean(first_losses)) if first_losses else float("nan"),
                               "last_loss_ema": log.ema.get("loss", float("nan")), "ema": dict(log.ema)}
    _finish(cfg, s, run_dir, summary, step)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return summary
