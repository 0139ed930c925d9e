"""The change combiner (ours, issue 16): a logistic regression over per-pair features the model
already has at inference, replacing the projection head's ``sigmoid(w_d d + b_d)``.

Features of a pair (keyframe object 1, live object 2), in ``COMBINER_FEATURES`` order:
``d`` the head's distance; ``aspect`` = |log((w2/h2) / (w1/h1))| and ``log_area`` = |log(a2 / a1)| of
the boxes; ``log_min_h`` = log min(h1, h2) (pixels) and ``d_log_min_h`` = d * log_min_h (small
objects have noisier distances); ``chroma`` = L2 distance of the chromaticity (r, g, b) / (r + g + b)
of the mean colour of the two RoIAligned pixel patches; ``ncc`` = normalised cross-correlation of
the two RGB patches. p = sigmoid(w . f + b); w, b are buffers (``change_net.combiner.weight`` (7,),
``change_net.combiner.bias`` (1,)), fitted class-balanced by ``objcd fit-combiner``
(``train/change_combiner.py``), not by backpropagation.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

COMBINER_FEATURES = ("d", "aspect", "log_area", "log_min_h", "d_log_min_h", "chroma", "ncc")


#: box sides are clamped to [1, MAX_SIDE_PX] px: finite but absurd boxes (a hostile stored encoding)
#: give finite features, never an inf / NaN probability
MAX_SIDE_PX = 1e5


def _wh(boxes: Tensor) -> tuple:
    b = boxes.double()
    w = torch.nan_to_num(b[:, 2] - b[:, 0], nan=1.0, posinf=MAX_SIDE_PX, neginf=1.0)
    h = torch.nan_to_num(b[:, 3] - b[:, 1], nan=1.0, posinf=MAX_SIDE_PX, neginf=1.0)
    return w.clamp(1.0, MAX_SIDE_PX).float(), h.clamp(1.0, MAX_SIDE_PX).float()


def _ncc(P1: Tensor, P2: Tensor) -> Tensor:
    a, b = P1.reshape(len(P1), -1).float(), P2.reshape(len(P2), -1).float()
    a = (a - a.mean(1, keepdim=True)) / a.std(1, unbiased=False, keepdim=True).clamp_min(1e-3)
    b = (b - b.mean(1, keepdim=True)) / b.std(1, unbiased=False, keepdim=True).clamp_min(1e-3)
    return (a * b).mean(1)


def _chromaticity(P: Tensor) -> Tensor:
    m = P.float().mean((2, 3))
    return m / m.sum(1, keepdim=True).clamp_min(1e-3)


def pair_features(d: Tensor, boxes1: Tensor, boxes2: Tensor, P1: Tensor, P2: Tensor) -> Tensor:
    """(K, 7) features of K pairs: distance d (K,), boxes (K, 4) xyxy pixels, pixel patches (K, 3, S, S)."""
    if not (len(d) == len(boxes1) == len(boxes2) == len(P1) == len(P2)):
        raise ValueError(f"combiner inputs differ in length: {len(d)}, {len(boxes1)}, {len(boxes2)}, "
                         f"{len(P1)}, {len(P2)}")
    w1, h1 = _wh(boxes1)
    w2, h2 = _wh(boxes2)
    d = d.float()
    log_min_h = torch.log(torch.minimum(h1, h2))
    F = torch.stack([
        d, torch.log((w2 / h2) / (w1 / h1)).abs(), torch.log((w2 * h2) / (w1 * h1)).abs(), log_min_h,
        d * log_min_h, (_chromaticity(P1) - _chromaticity(P2)).norm(dim=1), _ncc(P1, P2)], 1)
    return torch.nan_to_num(F, nan=0.0, posinf=1e6, neginf=-1e6)


class ChangeCombiner(nn.Module):
    """p = sigmoid(weight . pair_features + bias); an unfitted combiner (all zeros) gives p = 0.5."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("weight", torch.zeros(len(COMBINER_FEATURES)))
        self.register_buffer("bias", torch.zeros(1))

    def set(self, weight: Tensor, bias: float) -> None:
        weight = torch.as_tensor(weight, dtype=torch.float32).reshape(-1)
        if weight.shape != self.weight.shape or not torch.isfinite(weight).all() or not abs(float(bias)) < 1e6:
            raise ValueError(f"combiner needs {len(COMBINER_FEATURES)} finite weights and a finite bias, got "
                             f"{tuple(weight.shape)} / {bias}")
        self.weight.copy_(weight)
        self.bias.fill_(float(bias))

    def forward(self, d: Tensor, boxes1: Optional[Tensor], boxes2: Optional[Tensor], P1: Optional[Tensor],
                P2: Optional[Tensor]) -> Tensor:
        """The change probability (K,)."""
        if boxes1 is None or boxes2 is None or P1 is None or P2 is None:
            raise ValueError("the change combiner needs both views' boxes and pixel patches "
                             "(change_combiner: logistic)")
        return torch.sigmoid(pair_features(d, boxes1, boxes2, P1, P2) @ self.weight + self.bias)
