"""Object matching: EGMNet (FC / DT) and the baselines NN, ENN and GMN of the paper.

Graph 1 is the map keyframe (image 0), graph 2 the live frame (image 1); F follows
``x_live^T F x_keyframe = 0`` and ``S[i, j]`` is the confidence that keyframe
object i is live object j.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch
from torch import Tensor, nn

from ..geometry import epipolar_weight, normalized_epipolar_distance
from .affinity import EdgeAffinity, node_affinity
from .sinkhorn import log_sinkhorn_dustbin
from .spectral import spectral_matching

#: method -> (uses the epipolar term, uses graph matching)
METHODS = {
    "nn": (False, False),
    "enn": (True, False),
    "gmn": (False, True),
    "egmnet_fc": (True, True),
    "egmnet_dt": (True, True),
}
NORMALIZATIONS = ("none", "sinkhorn_dustbin")
FEATURE_NORMS = ("l2", "none")


def method_graph_kind(method: str) -> str:
    """Object graph of a method: full for EGMNet (FC), Delaunay otherwise (GMN as Zanfir et al.)."""
    if method not in METHODS:
        raise ValueError(f"matching method must be one of {sorted(METHODS)}, got {method!r}")
    return "full" if method == "egmnet_fc" else "delaunay"


@dataclass
class ObjectGraph:
    """One view's object graph: boxes (N, 4) xyxy pixels, node features (N, C+2),
    directed edges (E, 2) and their features (E, C)."""

    boxes: Tensor
    node_feat: Tensor
    edges: Tensor
    edge_feat: Tensor

    @property
    def num_nodes(self) -> int:
        return int(self.boxes.shape[0])


@dataclass
class MatchOutput:
    """Matching matrix S (n, m) in [0, 1]; with the dustbin extension also the log
    assignment (n+1, m+1). D and W: epipolar distance and weight (None without F or term)."""

    S: Tensor
    log_assignment: Optional[Tensor] = None
    D: Optional[Tensor] = None
    W: Optional[Tensor] = None


def _max_normalize(v: Tensor) -> Tensor:
    """Scale a nonnegative score matrix so that its largest entry is 1 (the paper does not
    state S's scale; this makes gamma a fraction of the best match's confidence)."""
    if v.numel() == 0:
        return v
    return v / v.max().clamp_min(1e-12)


class GraphMatcher(nn.Module):
    """S = GraphMatch(Mp, Me) for the selected method.

    - nn:  S from the node affinity relu(X1 X2^T) alone;
    - enn: the same times the epipolar weight;
    - gmn: spectral graph matching without the epipolar term (Delaunay graphs);
    - egmnet_fc / egmnet_dt: spectral matching with the epipolar-weighted Mp.
    ``normalization="sinkhorn_dustbin"`` (our extension) adds a dustbin Sinkhorn.
    ``feature_norm="l2"`` scales node and edge features to unit length before the
    affinities (cosine similarities, bounded): with raw inner products a few
    high-norm objects dominate M and the leading eigenvector concentrates on them.
    The paper does not say; "none" is the literal X1 X2^T. ``edge_balance`` scales
    Me by n m / (p q), the inverse of the mean number of edge pairs per node pair.
    """

    def __init__(self, edge_channels: int, method: str = "egmnet_dt", mu: Union[float, str] = 2.0,
                 iterations: int = 50, normalization: str = "none", tau: float = 50.0,
                 sinkhorn_iterations: int = 20, feature_norm: str = "l2", edge_balance: bool = True) -> None:
        super().__init__()
        self.edge_balance = bool(edge_balance)
        method_graph_kind(method)
        if feature_norm not in FEATURE_NORMS:
            raise ValueError(f"feature_norm must be one of {FEATURE_NORMS}, got {feature_norm!r}")
        self.feature_norm = feature_norm
        if normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
        self.method, self.mu, self.iterations = method, mu, int(iterations)
        self.normalization, self.tau, self.sinkhorn_iterations = normalization, float(tau), sinkhorn_iterations
        self.edge_affinity = EdgeAffinity(edge_channels)
        if normalization == "sinkhorn_dustbin":
            self.bin_score = nn.Parameter(torch.tensor(0.5 * self.tau))

    @property
    def uses_epipolar(self) -> bool:
        return METHODS[self.method][0]

    def epipolar(self, g1: ObjectGraph, g2: ObjectGraph, F: Optional[Tensor]) -> Tuple[Optional[Tensor], Optional[Tensor]]:
        """(D, W) for the two graphs, or (None, None) when unused or F is None."""
        if not self.uses_epipolar or F is None:
            return None, None
        b1 = g1.boxes.detach().to(torch.float64)
        b2 = g2.boxes.detach().to(torch.float64)
        D = normalized_epipolar_distance(torch.as_tensor(F, dtype=torch.float64), b1, b2)
        W = epipolar_weight(D, self.mu)
        return D.to(g1.node_feat.dtype), W.to(g1.node_feat.dtype)

    def _norm(self, x: Tensor) -> Tensor:
        return nn.functional.normalize(x, dim=1) if self.feature_norm == "l2" and x.shape[0] else x

    def forward(self, g1: ObjectGraph, g2: ObjectGraph, F: Optional[Tensor] = None) -> MatchOutput:
        D, W = self.epipolar(g1, g2, F)
        Mp = node_affinity(self._norm(g1.node_feat), self._norm(g2.node_feat), W)
        if METHODS[self.method][1]:
            Me = self.edge_affinity(self._norm(g1.edge_feat), self._norm(g2.edge_feat))
            if self.edge_balance and Me.numel():
                # each node pair (i, a) collects deg(i) * deg(a) edge terms but one node term:
                # divide by the mean count, n m / (p q), so neither term swamps the other
                Me = Me * (g1.num_nodes * g2.num_nodes / float(Me.shape[0] * Me.shape[1]))
            v = spectral_matching(Mp, Me, g1.edges, g2.edges, self.iterations)
        else:
            v = Mp
        S = _max_normalize(v)
        out = MatchOutput(S=S, D=D, W=W)
        if self.normalization == "sinkhorn_dustbin":
            out.log_assignment = log_sinkhorn_dustbin(self.tau * S, self.bin_score, self.sinkhorn_iterations)
            out.S = out.log_assignment[:-1, :-1].exp()
        return out


CONFIDENCES = ("softmax", "raw")


def match_confidence(S: Tensor, kind: str = "softmax", tau: float = 50.0) -> Tensor:
    """Confidence compared with gamma at inference.

    ``"raw"``: S itself. ``"softmax"``: ``min(R12, R21)`` with the row / column
    softmax of ``tau * S`` that L_gm trains (the paper reads S as these two
    probability matrices); it is the probability, both ways, that the pair is the
    match. Row and column argmax are the same for S and R, only the scale differs.
    """
    if kind == "raw" or S.numel() == 0:
        return S
    if kind != "softmax":
        raise ValueError(f"confidence must be one of {CONFIDENCES}, got {kind!r}")
    logits = tau * S
    return torch.minimum(torch.softmax(logits, 1), torch.softmax(logits, 0))


def mutual_matches(S: Tensor, gamma: float = 0.5, confidence: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """Eq. matching_inf: pairs (i, j) with j = argmax_t S_it, i = argmax_t S_tj and
    confidence_ij > gamma (confidence defaults to S).

    Returns (K, 2) int64 pairs (keyframe index, live index) sorted by i, and their confidence (K,).
    """
    n, m = S.shape
    if n == 0 or m == 0:
        return torch.zeros((0, 2), dtype=torch.long, device=S.device), S.new_zeros((0,))
    S = S.detach()
    C = S if confidence is None else confidence.detach()
    j_best = S.argmax(1)
    i_best = S.argmax(0)
    i = torch.arange(n, device=S.device)
    keep = (i_best[j_best] == i) & (C[i, j_best] > gamma)
    pairs = torch.stack([i[keep], j_best[keep]], 1)
    return pairs, C[pairs[:, 0], pairs[:, 1]]
