"""Object attention of OBJ-CDNet (after Jetley et al., "Learn to pay attention")."""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor, nn


class ObjectAttention(nn.Module):
    """``o_g = GMP(conv(O))``, ``c_ij = u^T ReLU(o_ij + o_g)``, ``alpha = softmax_ij(c)``.

    Correction of the paper's ``c_ij = u^T (o_ij + o_g)``: there ``u^T o_g`` is the
    same for every cell and cancels in the softmax, so the global context (and the
    conv) would have no effect and no gradient. The ReLU makes it gate the cells.

    Input O: (N, C, h, w) RoI features. Returns the attention map alpha (N, h, w),
    summing to 1 over the cells, and the attended feature ``sum_ij alpha_ij o_ij`` (N, C).
    """

    def __init__(self, channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, kernel_size, padding=kernel_size // 2)
        self.u = nn.Linear(channels, 1, bias=False)

    def forward(self, O: Tensor) -> Tuple[Tensor, Tensor]:
        N, C, h, w = O.shape
        if N == 0:
            return O.new_zeros((0, h, w)), O.new_zeros((0, C))
        o_g = torch.amax(self.conv(O), dim=(2, 3))  # (N, C)
        cells = O.flatten(2).transpose(1, 2)  # (N, hw, C)
        c = self.u(torch.relu(cells + o_g[:, None, :])).squeeze(-1)  # (N, hw)
        alpha = torch.softmax(c, dim=1)
        attended = torch.bmm(alpha[:, None, :], cells).squeeze(1)
        return alpha.reshape(N, h, w), attended
