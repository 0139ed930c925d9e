"""Losses of OBJ-CDNet: graph matching L_gm (and its dustbin variant) and contrastive L_cd.

The detector loss L_obj is torchvision's; the total is the unweighted sum.
"""
from __future__ import annotations

import torch
from torch import Tensor


def _check_matches(matches: Tensor, n: int, m: int) -> Tensor:
    matches = torch.as_tensor(matches, dtype=torch.long).reshape(-1, 2)
    if matches.numel() and (matches.min() < 0 or matches[:, 0].max() >= n or matches[:, 1].max() >= m):
        raise ValueError(f"ground-truth matches index outside the ({n}, {m}) matching matrix")
    return matches


def graph_matching_loss(S: Tensor, matches: Tensor, tau: float = 50.0) -> Tensor:
    """``L_gm = -sum_{ij} S^gt_ij (log R^{1->2}_ij + log R^{2->1}_ij)`` over the gt matches.

    R are the row- and column-softmax of ``tau * S`` (tau: the paper's temperature,
    50). Rows and columns without a ground-truth match contribute nothing (S^gt is
    zero there), as in the paper. Averaged over the matches so the scale does not
    depend on the object count; zero (with a graph) when there are no matches.
    """
    n, m = S.shape
    matches = _check_matches(matches, n, m).to(S.device)
    if matches.shape[0] == 0:
        return S.sum() * 0.0
    logits = tau * S
    i, j = matches[:, 0], matches[:, 1]
    r12 = torch.log_softmax(logits, 1)[i, j]
    r21 = torch.log_softmax(logits, 0)[i, j]
    return -(r12 + r21).mean()


def dustbin_matching_loss(log_assignment: Tensor, matches: Tensor) -> Tensor:
    """Negative log likelihood of the gt assignment incl. dustbins for unmatched nodes."""
    n, m = log_assignment.shape[0] - 1, log_assignment.shape[1] - 1
    matches = _check_matches(matches, n, m).to(log_assignment.device)
    rows = torch.ones(n, dtype=torch.bool, device=log_assignment.device)
    cols = torch.ones(m, dtype=torch.bool, device=log_assignment.device)
    rows[matches[:, 0]] = False
    cols[matches[:, 1]] = False
    terms = [log_assignment[matches[:, 0], matches[:, 1]],
             log_assignment[:n, m][rows], log_assignment[n, :m][cols]]
    allterms = torch.cat(terms)
    if allterms.numel() == 0:
        return log_assignment.sum() * 0.0
    return -allterms.mean()


def contrastive_loss(distance: Tensor, unchanged: Tensor, margin: float = 0.1) -> Tensor:
    """``L_cd = t d + (1 - t) max(margin - d, 0)``; t = 1 for unchanged pairs. Mean over pairs."""
    if distance.numel() == 0:
        return distance.sum() * 0.0
    t = torch.as_tensor(unchanged, dtype=distance.dtype, device=distance.device).reshape(-1)
    if t.shape != distance.shape:
        raise ValueError(f"{t.numel()} change labels for {distance.numel()} pairs")
    return (t * distance + (1 - t) * torch.clamp(margin - distance, min=0)).mean()


def balanced_bce(logits: Tensor, positive: Tensor) -> Tensor:
    """Class-balanced BCE with logits: mean over positives and mean over negatives, averaged."""
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    positive = positive.bool()
    terms = [bce(logits[m], positive[m].to(logits.dtype)) for m in (positive, ~positive) if m.any()]
    return torch.stack(terms).mean() if terms else logits.sum() * 0.0


def change_loss(head, out, unchanged: Tensor, margin: float = 0.1) -> Tensor:
    """L_cd of the paper's head; for a head with a calibrated output (``head.logit``) L_cd with
    each class averaged apart (changed pairs are about 12 % of the matched ones) plus the class-
    balanced BCE of its probability, so both terms see the rare changed pairs."""
    if not hasattr(head, "logit"):
        return contrastive_loss(out.distance, unchanged, margin)
    t = torch.as_tensor(unchanged, dtype=out.distance.dtype, device=out.distance.device).reshape(-1)
    if out.distance.numel() == 0:
        return out.distance.sum() * 0.0
    d = out.distance
    terms = [d[t > 0.5].mean() if (t > 0.5).any() else None,
             torch.clamp(margin - d[t < 0.5], min=0).mean() if (t < 0.5).any() else None]
    l_cd = torch.stack([x for x in terms if x is not None]).mean()
    raw = getattr(out, "raw", None)
    return l_cd + balanced_bce(head.logit(d if raw is None else raw), t < 0.5)
