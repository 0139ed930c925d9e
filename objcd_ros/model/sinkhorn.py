"""Our extension (off by default): Sinkhorn normalisation with a dustbin row and column.

The paper deliberately applies no bistochastic normalisation because objects may be
unmatched. A dustbin (as in SuperGlue) keeps partial matching possible while making
the scores a joint assignment; ``objcd eval`` can compare both.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor


def log_sinkhorn_dustbin(scores: Tensor, bin_score: Tensor, iterations: int = 20) -> Tensor:
    """Log assignment (n+1, m+1) from scores (n, m) with a dustbin of score ``bin_score``.

    Marginals: 1 per real row/column, m (n) for the dustbin row (column); the result
    is shifted so that every real row and column sums to about 1 in probability.
    """
    n, m = scores.shape
    if n == 0 or m == 0:  # every object of the non-empty side goes to the dustbin
        return scores.new_zeros((n + 1, m + 1)) + 0.0 * bin_score
    bins0 = bin_score.expand(n, 1)
    bins1 = bin_score.expand(1, m)
    alpha = bin_score.expand(1, 1)
    Z = torch.cat([torch.cat([scores, bins0], 1), torch.cat([bins1, alpha], 1)], 0)
    norm = -math.log(n + m)
    log_mu = torch.cat([scores.new_full((n,), norm), scores.new_full((1,), math.log(m) + norm)])
    log_nu = torch.cat([scores.new_full((m,), norm), scores.new_full((1,), math.log(n) + norm)])
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(int(iterations)):
        u = log_mu - torch.logsumexp(Z + v[None, :], dim=1)
        v = log_nu - torch.logsumexp(Z + u[:, None], dim=0)
    return Z + u[:, None] + v[None, :] - norm
