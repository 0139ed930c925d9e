"""The calibrated match gate (ours): an absolute "do these two objects match?" probability.

The paper thresholds S with gamma, but S is a relative score (max-normalised, or a
softmax over a row), so a lone unrelated pair always clears the threshold. The gate
decides existence per candidate pair with a probability that does not depend on
the other objects of the scene::

    p_ij = sigmoid(w_a cos(x_i, x_j) + w_e log W_ij + w_h log W^H_ij + b)

with the unit-length attended features x and the epipolar weight W (log W =
-D^2 / 2 mu^2, so w_e scales the geometric evidence) and, when the baseline is
small and the poses known, the rotation-homography position prior W^H (see
``matching.homography_distance``). The paper's assignment is
kept (mutual argmax on S); gamma = 0.5 then thresholds a real probability. It is
trained with a class-balanced binary cross entropy: positives are the true pairs,
negatives every candidate of an unmatched object and the top-k wrong candidates
of each matched one.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

LOG_W_FLOOR = -20.0  # log W is clamped here: a pair 6 mu off its epipolar line is as bad as any farther


class MatchGate(nn.Module):
    """``logits(cos, log_w)`` and ``forward`` -> probabilities; three scalars."""

    def __init__(self, w_a: float = 10.0, w_e: float = 1.0, b: float = -5.0, w_h: float = 1.0) -> None:
        super().__init__()
        self.w_a = nn.Parameter(torch.tensor(float(w_a)))
        self.w_e = nn.Parameter(torch.tensor(float(w_e)))
        self.b = nn.Parameter(torch.tensor(float(b)))
        self.w_h = nn.Parameter(torch.tensor(float(w_h)))

    def logits(self, cos: Tensor, log_w: Optional[Tensor] = None, log_wh: Optional[Tensor] = None) -> Tensor:
        z = self.w_a * cos + self.b
        if log_w is not None:
            z = z + self.w_e * log_w.to(z.dtype).clamp_min(LOG_W_FLOOR)
        if log_wh is not None:
            z = z + self.w_h * log_wh.to(z.dtype).clamp_min(LOG_W_FLOOR)
        return z

    def forward(self, cos: Tensor, log_w: Optional[Tensor] = None, log_wh: Optional[Tensor] = None) -> Tensor:
        return torch.sigmoid(self.logits(cos, log_w, log_wh))


def gate_targets(n: int, m: int, matches: Tensor, scores: Tensor, k: int = 3) -> tuple:
    """Boolean (n, m) masks (positives, negatives) for the gate loss.

    Negatives: every candidate of an unmatched object and, per matched object, its
    ``k`` highest-scoring wrong candidates (by ``scores``, e.g. the gate logits).
    """
    dev = scores.device
    pos = torch.zeros((n, m), dtype=torch.bool, device=dev)
    if n == 0 or m == 0:
        return pos, pos.clone()
    matches = matches.to(dev).reshape(-1, 2)
    pos[matches[:, 0], matches[:, 1]] = True
    row_m = pos.any(1)
    col_m = pos.any(0)
    neg = (~row_m)[:, None] | (~col_m)[None, :]
    if k > 0 and matches.shape[0]:
        wrong = scores.detach().masked_fill(pos, float("-inf"))
        kr, kc = min(k, m), min(k, n)
        top_r = wrong[matches[:, 0]].topk(kr, dim=1).indices  # (K, kr) columns
        top_c = wrong[:, matches[:, 1]].topk(kc, dim=0).indices  # (kc, K) rows
        neg[matches[:, 0, None].expand(-1, kr), top_r] = True
        neg[top_c, matches[None, :, 1].expand(kc, -1)] = True
    return pos, neg & ~pos


def gate_loss(logits: Tensor, pos: Tensor, neg: Tensor) -> Tensor:
    """Class-balanced BCE: mean over positives and mean over negatives, averaged."""
    bce = nn.functional.binary_cross_entropy_with_logits
    terms = []
    if pos.any():
        terms.append(bce(logits[pos], torch.ones_like(logits[pos])))
    if neg.any():
        terms.append(bce(logits[neg], torch.zeros_like(logits[neg])))
    if not terms:
        return logits.sum() * 0.0
    return torch.stack(terms).mean()
