"""Node and edge affinities of the object graphs (eqs. node_affinity, edge_affinity)."""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn


def node_affinity(X1: Tensor, X2: Tensor, weight: Optional[Tensor] = None) -> Tensor:
    """``Mp = relu(X1 X2^T) * W_e`` (n, m); ``weight`` None means no epipolar term.

    The product is rectified so that the affinity stays nonnegative: the paper's
    ResNet features are post-ReLU, FPN outputs are not, and power iteration needs a
    nonnegative M to converge to its Perron vector.
    """
    Mp = torch.relu(X1 @ X2.t())
    return Mp if weight is None else Mp * weight.to(Mp.dtype)


class EdgeAffinity(nn.Module):
    """``Me = relu(H1 Lambda H2^T)`` with the block-symmetric ``Lambda = [[A, B], [B, A]]``.

    As in Zanfir et al., the two half-blocks are shared so that Lambda is symmetric
    under swapping the halves of the edge feature. Initialised to the identity.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        if channels % 2:
            raise ValueError(f"edge feature size must be even for a block-symmetric Lambda, got {channels}")
        h = channels // 2
        self.A = nn.Parameter(torch.eye(h))
        self.B = nn.Parameter(torch.zeros(h, h))

    @property
    def Lambda(self) -> Tensor:
        """The (d, d) parameter matrix."""
        return torch.cat([torch.cat([self.A, self.B], 1), torch.cat([self.B, self.A], 1)], 0)

    def forward(self, H1: Tensor, H2: Tensor) -> Tensor:
        return torch.relu(H1 @ self.Lambda @ H2.t())
