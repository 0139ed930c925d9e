"""``objcd fit-combiner``: fit the change combiner (``model/change_combiner.py``) of a model on the
ground-truth matches of dataset folders the change head never trained on, and write the model
with ``change_combiner: logistic``. Seconds of CPU: no backpropagation through the network."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any, Dict, Sequence, Tuple

import numpy as np
import torch

from ..model.change_combiner import COMBINER_FEATURES
from .metrics import recall_at_precision, roc_auc


def collect(model: Any, data: Path, progress: bool = False) -> Dict[str, np.ndarray]:
    """Per ground-truth match of every pair of ``data`` (ground-truth boxes): the combiner's features
    ``X`` (N, 7), ``changed`` (N,), ``same`` category (N,), the head's own probability ``p_head`` (N,)."""
    from tqdm import tqdm

    from ..data.dataset import load_dataset
    from ..model.change_combiner import pair_features

    ds = load_dataset(data, load_depth=False)
    X, y, same, p = [], [], [], []
    net = model.change_net
    for k in tqdm(range(len(ds)), desc=Path(data).name, unit="pair", disable=not progress, file=sys.stderr):
        s = ds[k]
        if len(s.matches) == 0:
            continue
        with torch.no_grad():
            kv = model.encode(s.image0, boxes=s.boxes0, labels=s.labels0)
            lv = model.encode(s.image1, boxes=s.boxes1, labels=s.labels1)
            i, j = torch.as_tensor(s.matches[:, 0]).long(), torch.as_tensor(s.matches[:, 1]).long()
            if kv.pixels is None or lv.pixels is None:
                raise ValueError("the change combiner needs a change head with pixels (change_pixels: true)")
            ch = net(kv.O[i], lv.O[j], kv.pixels[i], lv.pixels[j], kv.boxes[i], lv.boxes[j])
            X.append(pair_features(ch.distance, kv.boxes[i], lv.boxes[j], kv.pixels[i], lv.pixels[j]).numpy())
            p.append(torch.sigmoid(net.logit(ch.raw)).numpy())
        y.append(s.match_changed)
        same.append(s.labels0[s.matches[:, 0]] == s.labels1[s.matches[:, 1]])
    if not X:
        raise ValueError(f"no ground-truth matches in {data}")
    return {"X": np.concatenate(X).astype(np.float64), "changed": np.concatenate(y).astype(bool),
            "same": np.concatenate(same).astype(bool), "p_head": np.concatenate(p).astype(np.float64)}


def fit_logistic(X: np.ndarray, y: np.ndarray, lam: float = 1e-2) -> Tuple[np.ndarray, float]:
    """Class-balanced logistic regression (each class weighs half), L2 ``lam`` on the standardised
    weights; returns (weights, bias) on the raw features. p = 0.5 is the balanced decision point."""
    from scipy.optimize import minimize

    X, y = np.asarray(X, np.float64), np.asarray(y, np.float64)
    if not (0 < y.sum() < len(y)):
        raise ValueError("the combiner fit needs changed and unchanged pairs")
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Xs = (X - mu) / sd
    w = np.where(y > 0.5, 0.5 / y.mean(), 0.5 / (1 - y.mean()))

    def loss(th: np.ndarray) -> tuple:
        z = Xs @ th[:-1] + th[-1]
        g = w * (1 / (1 + np.exp(-z)) - y)
        value = (w * (np.logaddexp(0, z) - y * z)).mean() + lam * (th[:-1] ** 2).sum()
        return value, np.r_[Xs.T @ g / len(y) + 2 * lam * th[:-1], g.mean()]

    th = minimize(loss, np.zeros(X.shape[1] + 1), jac=True, method="L-BFGS-B").x
    weights = th[:-1] / sd
    return weights, float(th[-1] - weights @ mu)


def figures(score: np.ndarray, changed: np.ndarray, same: np.ndarray) -> Dict[str, float]:
    """AUC (all; replaced by the same category vs unchanged) and the best recall at precision >= 0.8."""
    return {"auc": roc_auc(score, changed), "auc_same": roc_auc(score[same], changed[same]),
            "r_at_p80": recall_at_precision(score, changed, 0.8)[0]}


def with_combiner(weights: Path, w: np.ndarray, b: float, threshold: float):
    """The model of ``weights`` with a fitted combiner (``change_combiner: logistic``,
    ``change_threshold`` = ``threshold``); every other tensor kept."""
    from ..model.objcdnet import OBJCDNet
    from ..model.weights import load

    base = load(weights)
    cfg = dataclasses.replace(base.cfg, change_combiner="logistic", change_threshold=float(threshold))
    model = OBJCDNet(cfg, load_pretrained=False)
    state = {k: v for k, v in base.state_dict().items() if not k.startswith("change_net.combiner.")}
    missing = model.load_state_dict(state, strict=False)
    if missing.unexpected_keys or set(missing.missing_keys) != {"change_net.combiner.weight", "change_net.combiner.bias"}:
        raise ValueError(f"{weights}: its change head does not take a combiner ({missing})")
    model.change_net.combiner.set(torch.as_tensor(w), b)
    return model.eval()


def run_fit(weights: Path, data: Sequence[Path], out: Path, lam: float = 1e-2, threshold: float = 0.5,
            progress: bool = True) -> Dict[str, Any]:
    """``objcd fit-combiner``: collect, fit, write ``out/default.safetensors`` (+ .yaml); the figures
    of the head and the combiner on the fitting data (in sample)."""
    from ..model.weights import load, save

    model = load(weights)
    if model.cfg.change_head != "projection" or not model.cfg.change_pixels:
        raise ValueError("fit-combiner needs a projection change head with pixels")
    parts = [collect(model, Path(d), progress) for d in data]
    X = np.concatenate([q["X"] for q in parts])
    y = np.concatenate([q["changed"] for q in parts])
    same = np.concatenate([q["same"] for q in parts])
    w, b = fit_logistic(X, y, lam)
    fitted = with_combiner(Path(weights), w, b, threshold)
    path = save(fitted, Path(out) / "default.safetensors")
    head = np.concatenate([q["p_head"] for q in parts])
    return {"model": str(path), "weights": dict(zip(COMBINER_FEATURES, map(float, w))), "bias": b,
            "pairs": int(len(y)), "changed": int(y.sum()), "head": figures(head, y, same),
            "combiner": figures(X @ w + b, y, same)}
