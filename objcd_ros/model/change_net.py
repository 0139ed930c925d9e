"""Change detection network: change attention beta and contrastive feature distance."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass
class ChangeOutput:
    """Per matched pair: change attention maps (K, h, w), unit-length attended features (K, C), distance (K,)."""

    beta1: Tensor
    beta2: Tensor
    c1: Tensor
    c2: Tensor
    distance: Tensor


class ChangeNet(nn.Module):
    """``beta_v = softmax_ij(conv2(conv1([O_v; O_1 - O_2])))``, ``c_v = sum beta_v O_v``,
    ``d = ||c_1 - c_2||^2`` with c_1, c_2 scaled to unit length (ours: d lies in [0, 4]
    whatever the feature scale, so the margin 0.1 and the threshold 0.05 keep one meaning).

    conv1 (3x3, then ReLU) and conv2 (1x1 to one channel) are shared by both views.
    """

    def __init__(self, channels: int, hidden: int = 64) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(2 * channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, 1, 1)

    def _beta(self, O: Tensor, diff: Tensor) -> Tensor:
        logits = self.conv2(torch.relu(self.conv1(torch.cat([O, diff], 1))))  # (K, 1, h, w)
        K, _, h, w = logits.shape
        return torch.softmax(logits.reshape(K, h * w), 1).reshape(K, h, w)

    def forward(self, O1: Tensor, O2: Tensor) -> ChangeOutput:
        if O1.shape != O2.shape:
            raise ValueError(f"paired RoI features differ in shape: {tuple(O1.shape)} vs {tuple(O2.shape)}")
        K, C, h, w = O1.shape
        if K == 0:
            z = O1.new_zeros((0, h, w))
            return ChangeOutput(z, z, O1.new_zeros((0, C)), O1.new_zeros((0, C)), O1.new_zeros((0,)))
        diff = O1 - O2
        b1, b2 = self._beta(O1, diff), self._beta(O2, diff)
        c1 = nn.functional.normalize(torch.einsum("khw,kchw->kc", b1, O1), dim=1)
        c2 = nn.functional.normalize(torch.einsum("khw,kchw->kc", b2, O2), dim=1)
        return ChangeOutput(b1, b2, c1, c2, ((c1 - c2) ** 2).sum(1))
