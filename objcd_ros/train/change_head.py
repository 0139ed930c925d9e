"""Train the change head alone on cached RoI features of a frozen detector (``objcd train-change``).

The change network only reads the 7x7 RoI features (and, with ``change_pixels``,
the pixels) of matched objects, so with the detector frozen its training does not
need the backbone again: ``change_cache.build_cache`` pools every object once, and
here Adam steps over balanced batches (half changed, half unchanged matched pairs,
each side at a random one of the cached box variants, optionally one side relit and a
share of the unchanged pairs mined among the highest-scoring ones). The validation
cache's ROC AUC picks the best step; the head's two output scalars are then refit on it
so its probability is calibrated (class-balanced, like the match gate).
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np
import torch

from .change_cache import ChangeCache, balanced_draw
from .metrics import recall_at_precision, roc_auc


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
    patience: int = 0  # stop after this many validations without a better AUC (0: never)
    photo_prob: float = 0.0  # share of pairs whose one view is a photometric variant (caches with photo > 0)
    hard_share: float = 0.0  # share of the unchanged half drawn from the highest-scoring unchanged pairs
    hard_pool: float = 0.1  # ... the top this share of the unchanged training pairs, re-mined at each validation


@torch.no_grad()
def scores_on(head, cache: ChangeCache, batch: int = 512, rows: Optional[torch.Tensor] = None
              ) -> Dict[str, np.ndarray]:
    """Distances, raw scores and probabilities of the cached pairs ``rows`` (default all) at the exact boxes."""
    was = head.training
    head.eval()
    rows = torch.arange(len(cache)) if rows is None else rows
    d, r, p = [], [], []
    for s in range(0, len(rows), batch):
        O1, O2, P1, P2, _ = cache.batch(rows[s:s + batch])
        out = head(O1, O2, P1, P2)
        d.append(out.distance)
        r.append(out.raw if out.raw is not None else out.distance)
        p.append(out.probability if out.probability is not None else out.distance)
    head.train(was)
    return {"distance": torch.cat(d).numpy(), "raw": torch.cat(r).numpy(), "probability": torch.cat(p).numpy()}


def head_metrics(head, cache: ChangeCache) -> Dict[str, float]:
    """ROC AUC of changed vs unchanged (all, same-category replacements), the best recall at
    precision >= 0.8, and the share of changed / unchanged pairs above 0.5 and 0.7, on a cache."""
    s = scores_on(head, cache)["probability"]
    y = cache.changed.numpy()
    same = cache.same_category.numpy()
    m = {"auc": roc_auc(s, y), "auc_same_category": roc_auc(s[same], y[same]),
         "r_at_p80": recall_at_precision(s, y, 0.8)[0], "pairs": int(len(y)), "changed": int(y.sum())}
    for t in (0.5, 0.7):
        m[f"changed_above_{t}"] = float((s[y] > t).mean()) if y.any() else float("nan")
        m[f"unchanged_above_{t}"] = float((s[~y] > t).mean()) if (~y).any() else float("nan")
    return m


def calibrate_head(head, cache: ChangeCache, steps: int = 300) -> Dict[str, float]:
    """Refit ``w_d``, ``b_d`` by class-balanced logistic regression on the cache's raw scores."""
    from ..model.losses import balanced_bce

    d = torch.as_tensor(scores_on(head, cache)["raw"])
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
    return {"bce_before": before, "bce_after": min(before, after), "w_d": float(head.w_d.detach()),
            "b_d": float(head.b_d.detach())}


def _variants(train: ChangeCache, n: int, cfg: ChangeHeadConfig, g: torch.Generator) -> tuple:
    """Box variants of both views of n pairs; with ``photo_prob`` one view of that share of the
    pairs is a photometric variant (the two views of a pair were taken in other light)."""
    v0 = torch.randint(train.variants, (n,), generator=g)
    v1 = torch.randint(train.variants, (n,), generator=g)
    if train.photo and cfg.photo_prob > 0:
        use = torch.rand(n, generator=g) < cfg.photo_prob
        first = torch.rand(n, generator=g) < 0.5
        pv = train.variants + torch.randint(train.photo, (n,), generator=g)
        v0, v1 = torch.where(use & first, pv, v0), torch.where(use & ~first, pv, v1)
    return v0, v1


def _mine(head, train: ChangeCache, neg: torch.Tensor, pool: float) -> torch.Tensor:
    """The unchanged training pairs of the highest change scores (the top ``pool`` share)."""
    s = torch.as_tensor(scores_on(head, train, rows=neg)["raw"])
    k = max(1, int(len(neg) * pool))
    return neg[torch.topk(s, k).indices]


def _step(head, opt, sched, train: ChangeCache, idx: torch.Tensor, cfg: ChangeHeadConfig,
          g: torch.Generator) -> float:
    """One Adam step on the pairs ``idx``; either view may be the keyframe (random swap)."""
    from ..model.losses import change_loss

    v0, v1 = _variants(train, len(idx), cfg, g)
    O1, O2, P1, P2, changed = train.batch(idx, v0, v1)
    swap = torch.rand(len(idx), generator=g) < 0.5
    O1, O2 = torch.where(swap[:, None, None, None], O2, O1), torch.where(swap[:, None, None, None], O1, O2)
    if P1.numel():
        P1, P2 = torch.where(swap[:, None, None, None], P2, P1), torch.where(swap[:, None, None, None], P1, P2)
    loss = change_loss(head, head(O1, O2, P1, P2), (~changed).float(), cfg.margin)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(head.parameters(), 10.0)
    opt.step()
    sched.step()
    return float(loss.detach())


def train_head(head, train: ChangeCache, val: Optional[ChangeCache], cfg: ChangeHeadConfig,
               log: Optional[Path] = None, progress: bool = True) -> Dict[str, Any]:
    """Adam on balanced batches; keeps (and loads back) the head of the best validation AUC;
    with ``hard_share`` mines the hardest unchanged pairs at each validation."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.05)
    g = torch.Generator().manual_seed(cfg.seed + 1)
    pos, neg = train.changed.nonzero().flatten(), (~train.changed).nonzero().flatten()
    if not len(pos) or not len(neg):
        raise ValueError("the cache needs both changed and unchanged matched pairs")
    best, best_state, history, hard, stale = {"auc": -1.0, "step": 0}, None, [], None, 0
    t0 = time.perf_counter()
    head.train()
    for step in range(1, cfg.steps + 1):
        idx = balanced_draw(pos, neg, hard, cfg.batch_size, cfg.hard_share, g)
        loss = _step(head, opt, sched, train, idx, cfg, g)
        if val is None or not (step % cfg.eval_every == 0 or step == cfg.steps):
            continue
        m = head_metrics(head, val)
        row = {"step": step, "loss": loss, "wall_s": round(time.perf_counter() - t0, 1), **m}
        history.append(row)
        if progress:
            print(json.dumps(row), file=sys.stderr, flush=True)
        if log is not None:
            with open(log, "a") as f:
                f.write(json.dumps(row) + "\n")
        stale += 1
        if m["auc"] > best["auc"]:
            best, stale = {"auc": m["auc"], "r_at_p80": m["r_at_p80"], "step": step}, 0
            best_state = {k: v.detach().clone() for k, v in head.state_dict().items()}
        if cfg.patience and stale >= cfg.patience:
            break
        if cfg.hard_share > 0:
            hard = _mine(head, train, neg, cfg.hard_pool)
    if best_state is not None:
        head.load_state_dict(best_state)
    return {"best": best, "history": history, "wall_s": time.perf_counter() - t0}


@dataclasses.dataclass
class HeadSpec:
    """The architecture of a projection change head (its model-config keys) and its training-only dropout."""

    dim: int = 64
    hidden: int = 32
    pixels: bool = True
    pixel_size: int = 16
    features: str = "distance"
    dropout: float = 0.0

    def build(self, channels: int):
        from ..model.change_net import ProjectionChangeNet

        return ProjectionChangeNet(channels, self.hidden, self.dim, self.pixels, self.features, self.dropout)


@dataclasses.dataclass
class CacheSpec:
    """How the training caches are built: box variants per object, photometric variants, jitter sigma,
    pairs per dataset, and the folder (default ``out/cache``; one sub-folder per dataset folder name)."""

    variants: int = 3
    photo: int = 0
    jitter: float = 0.05
    limit: Optional[int] = None
    root: Optional[Path] = None


def with_change_head(weights: Path, head, spec: HeadSpec, threshold: float = 0.5):
    """The model of ``weights`` with ``head`` as its change network (``change_head: projection``,
    ``change_score: probability``, ``change_threshold`` = ``threshold``); all other weights kept."""
    from ..model.objcdnet import OBJCDNet
    from ..model.weights import load

    base = load(weights)
    cfg = dataclasses.replace(base.cfg, change_head="projection", change_dim=spec.dim, change_hidden=spec.hidden,
                              change_pixels=spec.pixels, change_pixel_size=spec.pixel_size,
                              change_features=spec.features, change_score="probability",
                              change_threshold=threshold, change_combiner="none")  # a new head needs a refit combiner
    model = OBJCDNet(cfg, load_pretrained=False)
    state = {k: v for k, v in base.state_dict().items() if not k.startswith("change_net.")}
    state.update({f"change_net.{k}": v for k, v in head.state_dict().items()})
    model.load_state_dict(state, strict=True)
    return model.eval()


def load_caches(weights: Path, data: Sequence[Path], val: Path, out: Path, spec: CacheSpec, pixel_size: int,
                seed: int, progress: bool) -> tuple:
    """Build (or reuse) the caches of the training folders and of the validation folder; load them."""
    from .change_cache import PIXELS_LARGE, build_cache

    root = Path(spec.root) if spec.root is not None else Path(out) / "cache"
    names = [Path(d).resolve().name for d in data]
    if len(set(names)) != len(names) or Path(val).resolve().name in names:
        raise ValueError(f"training and validation folders need distinct names (their cache folders): {names}")
    for k, d in enumerate(data):
        build_cache(weights, d, root / names[k], spec.variants, spec.jitter, spec.limit, seed=seed + 1 + 10 * k,
                    progress=progress, photo=spec.photo)
    vroot = root / Path(val).resolve().name
    build_cache(weights, val, vroot, 1, spec.jitter, None, seed=seed + 2, progress=progress)
    large = pixel_size == PIXELS_LARGE
    return ChangeCache([root / n for n in names], pixels32=large), ChangeCache(vroot, pixels32=large)


def run_change_training(weights: Path, data: Sequence[Path], val: Path, out: Path, cfg: ChangeHeadConfig,
                        spec: Optional[HeadSpec] = None, caches: Optional[CacheSpec] = None,
                        progress: bool = True) -> Dict[str, Any]:
    """``objcd train-change``: caches (kept in ``out/cache``, reused), training, calibration, export."""
    from ..model.weights import load, save

    spec, caches = spec or HeadSpec(), caches or CacheSpec()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    if spec.pixel_size not in (16, 32):
        raise ValueError(f"the cache holds 16 or 32 px pixel patches, not {spec.pixel_size}")
    train, vcache = load_caches(weights, [Path(d) for d in data], Path(val), out, caches, spec.pixel_size, cfg.seed,
                                progress)
    head = spec.build(load(weights).detector.out_channels)
    result = train_head(head, train, vcache, cfg, out / "log.jsonl", progress)
    result["calibration"] = calibrate_head(head, vcache)
    result["val"] = head_metrics(head, vcache)
    model = with_change_head(weights, head, spec)
    result["model"] = str(save(model, out / "model" / "default.safetensors"))
    result["config"] = dataclasses.asdict(cfg)
    result["head"], result["caches"] = dataclasses.asdict(spec), dataclasses.asdict(caches)
    result["train_pairs"], result["train_changed"] = len(train), int(train.changed.sum())
    (out / "summary.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    return result
