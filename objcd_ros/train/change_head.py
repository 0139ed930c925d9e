"""Train the change head alone on cached RoI features of a frozen detector (``objcd train-change``).

The change network only reads the 7x7 RoI features (and, with ``change_pixels``,
the pixels) of matched objects, so with the detector frozen its training does not
need the backbone again: ``change_cache.build_cache`` pools every object once, and
here Adam steps over balanced batches (half changed, half unchanged matched pairs,
each side at a random one of the cached box jitters). The validation cache's ROC
AUC picks the best step; the head's two output scalars are then refit on it so its
probability is calibrated (class-balanced, like the match gate).
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
import torch

from .change_cache import ChangeCache, iterate_balanced
from .metrics import roc_auc


@dataclasses.dataclass
class ChangeHeadConfig:
    """Settings of one change-head run (the head's own architecture keys live in the model config)."""

    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    margin: float = 1.0
    eval_every: int = 250
    seed: int = 0
    threads: int = 1


@torch.no_grad()
def scores_on(head, cache: ChangeCache, batch: int = 512) -> Dict[str, np.ndarray]:
    """Distances and probabilities of every cached pair at the exact boxes (variant 0)."""
    head.eval()
    d, p = [], []
    for s in range(0, len(cache), batch):
        idx = torch.arange(s, min(len(cache), s + batch))
        O1, O2, P1, P2, _ = cache.batch(idx)
        out = head(O1, O2, P1, P2)
        d.append(out.distance)
        p.append(out.probability if out.probability is not None else out.distance)
    head.train()
    return {"distance": torch.cat(d).numpy(), "probability": torch.cat(p).numpy()}


def head_metrics(head, cache: ChangeCache) -> Dict[str, float]:
    """ROC AUC of changed vs unchanged (all, same-category replacements) on a cache."""
    s = scores_on(head, cache)["probability"]
    y = cache.changed.numpy()
    same = cache.same_category.numpy()
    return {"auc": roc_auc(s, y), "auc_same_category": roc_auc(s[same], y[same]), "pairs": int(len(y)),
            "changed": int(y.sum())}


def calibrate_head(head, cache: ChangeCache, steps: int = 300) -> Dict[str, float]:
    """Refit ``w_d``, ``b_d`` by class-balanced logistic regression on the cache's distances."""
    from ..model.losses import balanced_bce

    d = torch.as_tensor(scores_on(head, cache)["distance"])
    y = cache.changed
    p = torch.nn.Parameter(torch.stack([head.w_d.detach(), head.b_d.detach()]).clone())
    opt = torch.optim.Adam([p], lr=0.05)
    before = float(balanced_bce(p[0] * d + p[1], y).detach())
    for _ in range(steps):
        opt.zero_grad()
        loss = balanced_bce(p[0] * d + p[1], y)
        loss.backward()
        opt.step()
    after = float(balanced_bce(p[0] * d + p[1], y).detach())
    if after < before:
        with torch.no_grad():
            head.w_d.copy_(p[0])
            head.b_d.copy_(p[1])
    return {"bce_before": before, "bce_after": min(before, after), "w_d": float(head.w_d), "b_d": float(head.b_d)}


def train_head(head, train: ChangeCache, val: Optional[ChangeCache], cfg: ChangeHeadConfig,
               log: Optional[Path] = None, progress: bool = True) -> Dict[str, Any]:
    """Adam on balanced batches; keeps (and loads back) the head of the best validation AUC."""
    from ..model.losses import change_loss

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.05)
    g = torch.Generator().manual_seed(cfg.seed + 1)
    batches = iterate_balanced(train, cfg.batch_size, cfg.seed)
    best = {"auc": -1.0, "step": 0}
    best_state = None
    history = []
    t0 = time.perf_counter()
    head.train()
    for step in range(1, cfg.steps + 1):
        idx = next(batches)
        v0 = torch.randint(train.variants, (len(idx),), generator=g)
        v1 = torch.randint(train.variants, (len(idx),), generator=g)
        O1, O2, P1, P2, changed = train.batch(idx, v0, v1)
        swap = torch.rand(len(idx), generator=g) < 0.5  # either view can be the keyframe
        O1, O2 = torch.where(swap[:, None, None, None], O2, O1), torch.where(swap[:, None, None, None], O1, O2)
        if P1.numel():
            P1, P2 = torch.where(swap[:, None, None, None], P2, P1), torch.where(swap[:, None, None, None], P1, P2)
        loss = change_loss(head, head(O1, O2, P1, P2), (~changed).float(), cfg.margin)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 10.0)
        opt.step()
        sched.step()
        if val is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
            m = head_metrics(head, val)
            row = {"step": step, "loss": float(loss.detach()), "wall_s": round(time.perf_counter() - t0, 1), **m}
            history.append(row)
            if progress:
                print(json.dumps(row), file=sys.stderr, flush=True)
            if log is not None:
                with open(log, "a") as f:
                    f.write(json.dumps(row) + "\n")
            if m["auc"] > best["auc"]:
                best = {"auc": m["auc"], "step": step}
                best_state = {k: v.detach().clone() for k, v in head.state_dict().items()}
    if best_state is not None:
        head.load_state_dict(best_state)
    return {"best": best, "history": history, "wall_s": time.perf_counter() - t0}


def with_change_head(weights: Path, head, dim: int, hidden: int, pixels: bool, threshold: float = 0.5):
    """The model of ``weights`` with ``head`` as its change network (``change_head: projection``,
    ``change_score: probability``, ``change_threshold`` = ``threshold``); all other weights kept."""
    from ..model.objcdnet import OBJCDNet
    from ..model.weights import load

    base = load(weights)
    cfg = dataclasses.replace(base.cfg, change_head="projection", change_dim=dim, change_hidden=hidden,
                              change_pixels=pixels, change_score="probability", change_threshold=threshold)
    model = OBJCDNet(cfg, load_pretrained=False)
    state = {k: v for k, v in base.state_dict().items() if not k.startswith("change_net.")}
    state.update({f"change_net.{k}": v for k, v in head.state_dict().items()})
    model.load_state_dict(state, strict=True)
    return model.eval()


def run_change_training(weights: Path, data: Path, val: Path, out: Path, cfg: ChangeHeadConfig, dim: int = 64,
                        hidden: int = 32, pixels: bool = True, variants: int = 3, jitter: float = 0.05,
                        limit: Optional[int] = None, progress: bool = True) -> Dict[str, Any]:
    """``objcd train-change``: caches (kept in ``out/cache``, reused), training, calibration, export."""
    from ..model.change_net import ProjectionChangeNet
    from ..model.weights import load, save
    from .change_cache import build_cache

    out = Path(out)
    torch.set_num_threads(cfg.threads)
    build_cache(weights, data, out / "cache" / "train", variants, jitter, limit, seed=cfg.seed + 1, progress=progress)
    build_cache(weights, val, out / "cache" / "val", 1, jitter, None, seed=cfg.seed + 2, progress=progress)
    train, vcache = ChangeCache(out / "cache" / "train"), ChangeCache(out / "cache" / "val")
    channels = load(weights).detector.out_channels
    head = ProjectionChangeNet(channels, hidden, dim, pixels)
    result = train_head(head, train, vcache, cfg, out / "log.jsonl", progress)
    result["calibration"] = calibrate_head(head, vcache)
    result["val"] = head_metrics(head, vcache)
    model = with_change_head(weights, head, dim, hidden, pixels)
    result["model"] = str(save(model, out / "model" / "default.safetensors"))
    result["config"] = dataclasses.asdict(cfg)
    result["train_pairs"], result["train_changed"] = len(train), int(train.changed.sum())
    (out / "summary.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    return result
