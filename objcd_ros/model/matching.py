"""Object matching: EGMNet (FC / DT) and the baselines NN, ENN and GMN of the paper.

Graph 1 is the map keyframe (image 0), graph 2 the live frame (image 1); F follows
``x_live^T F x_keyframe = 0`` and ``S[i, j]`` is the confidence that keyframe
object i is live object j.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional, Tuple, Union

import torch
from torch import Tensor, nn

from ..geometry import epipolar_weight, normalized_epipolar_distance
from .affinity import EdgeAffinity, node_affinity
from .config import CONFIDENCES, EPIPOLAR_NORMS, FEATURE_NORMS, METHODS, NORMALIZATIONS, ModelConfig
from .gate import LOG_W_FLOOR, MatchGate
from .sinkhorn import log_sinkhorn_dustbin
from .spectral import spectral_matching

__all__ = ["CONFIDENCES", "FEATURE_NORMS", "METHODS", "NORMALIZATIONS", "GraphMatcher", "MatchOutput",
           "ObjectGraph", "epipolar_distance", "match_confidence", "method_graph_kind", "mutual_matches"]


def method_graph_kind(method: str) -> str:
    """Object graph of a method: full for EGMNet (FC), Delaunay otherwise (GMN as Zanfir et al.)."""
    if method not in METHODS:
        raise ValueError(f"matching method must be one of {sorted(METHODS)}, got {method!r}")
    return "full" if method == "egmnet_fc" else "delaunay"


@dataclass
class ObjectGraph:
    """One view's object graph: boxes (N, 4) xyxy pixels, node features (N, C+2),
    directed edges (E, 2) and their features (E, C); ``appearance`` (N, C) the attended
    features the match gate compares (default: the node features)."""

    boxes: Tensor
    node_feat: Tensor
    edges: Tensor
    edge_feat: Tensor
    appearance: Optional[Tensor] = None

    @property
    def num_nodes(self) -> int:
        return int(self.boxes.shape[0])


@dataclass
class MatchOutput:
    """Matching matrix S (n, m) in [0, 1] (the assignment: mutual argmax); the gate's
    logits and probabilities P (n, m) (whether a pair exists); with the dustbin
    extension the log assignment (n+1, m+1). D and W: epipolar distance and weight
    (None without F or term)."""

    S: Tensor
    log_assignment: Optional[Tensor] = None
    D: Optional[Tensor] = None
    W: Optional[Tensor] = None
    gate_logits: Optional[Tensor] = None
    P: Optional[Tensor] = None
    A: Optional[Tensor] = None  # assignment scores whose mutual argmax gives the pairs (None: S)


def _max_normalize(v: Tensor) -> Tensor:
    """Scale a nonnegative score matrix so that its largest entry is 1 (the paper does not
    state S's scale; S is only used for the assignment and the relative L_gm)."""
    if v.numel() == 0:
        return v
    return v / v.max().clamp_min(1e-12)


def epipolar_distance(F: Tensor, boxes1: Tensor, boxes2: Tensor, norm: str = "box_j") -> Tensor:
    """D (n, m) between keyframe boxes (image 0) and live boxes (image 1).

    ``box_j``: the paper's text, the residual divided by live box j's size.
    ``box_i``: by keyframe box i's size; the residual vector lies in image 0, where
    box i lives (the paper's commented-out formula).
    """
    if norm not in EPIPOLAR_NORMS:
        raise ValueError(f"epipolar_norm must be one of {EPIPOLAR_NORMS}, got {norm!r}")
    if norm == "box_j":
        return normalized_epipolar_distance(F, boxes1, boxes2)
    F = torch.as_tensor(F, dtype=boxes1.dtype, device=boxes1.device)
    c1 = (boxes1[:, :2] + boxes1[:, 2:]) * 0.5
    wh1 = (boxes1[:, 2:] - boxes1[:, :2]).clamp(min=1.0)
    c2 = (boxes2[:, :2] + boxes2[:, 2:]) * 0.5
    p1 = torch.cat([c1, c1.new_ones((len(c1), 1))], 1)
    p2 = torch.cat([c2, c2.new_ones((len(c2), 1))], 1)
    lines = p2 @ F  # (m, 3): epipolar lines of the live centres in image 0
    ab = lines[:, :2]
    norm2 = (ab ** 2).sum(1)
    residual = p1 @ lines.t()  # (n, m)
    scale = (((ab[None, :, :] / wh1[:, None, :]) ** 2).sum(2)).sqrt()  # (n, m)
    safe = torch.where(norm2 > 0, norm2, torch.ones_like(norm2))
    D = residual.abs() * scale / safe[None, :]
    return torch.where((norm2 > 0)[None, :], D, torch.zeros_like(D))


def homography_distance(H: Tensor, boxes1: Tensor, boxes2: Tensor, norm: str = "box_j") -> Tensor:
    """(n, m) distance between keyframe box centres moved by H and live box centres,
    normalised per axis by box j's size (``box_j``) or box i's (``box_i``), like D."""
    H = torch.as_tensor(H, dtype=boxes1.dtype, device=boxes1.device)
    c1 = (boxes1[:, :2] + boxes1[:, 2:]) * 0.5
    p = torch.cat([c1, c1.new_ones((len(c1), 1))], 1) @ H.t()
    z = p[:, 2:3]
    p = p[:, :2] / torch.where(z.abs() > 1e-9, z, torch.full_like(z, 1e-9))
    c2 = (boxes2[:, :2] + boxes2[:, 2:]) * 0.5
    diff = p[:, None, :] - c2[None, :, :]  # (n, m, 2)
    wh = (boxes2 if norm == "box_j" else boxes1)
    wh = (wh[:, 2:] - wh[:, :2]).clamp(min=1.0)
    wh = wh[None, :, :] if norm == "box_j" else wh[:, None, :]
    D = ((diff / wh) ** 2).sum(2).sqrt()
    return torch.where(z[:, :1] > 0, D, torch.full_like(D, 1e3))  # behind the camera: far away


class GraphMatcher(nn.Module):
    """S = GraphMatch(Mp, Me) for the selected method, plus the match gate.

    - nn:  S from the node affinity relu(X1 X2^T) alone;
    - enn: the same times the epipolar weight;
    - gmn: spectral graph matching without the epipolar term (Delaunay graphs);
    - egmnet_fc / egmnet_dt: spectral matching with the epipolar-weighted Mp.
    ``normalization="sinkhorn_dustbin"`` (our extension) adds a dustbin Sinkhorn on
    the gate's logits (plus a learned multiple of S). ``feature_norm="l2"`` scales node
    and edge features to unit length before the affinities (cosine similarities,
    bounded); "none" is the literal X1 X2^T. ``edge_balance`` scales Me by n m / (p q),
    the inverse of the mean number of edge pairs per node pair.

    Built from a ``ModelConfig`` (keyword overrides make a modified copy, e.g.
    ``GraphMatcher(C, method="gmn")``).
    """

    def __init__(self, edge_channels: int, cfg: Optional[ModelConfig] = None, **overrides: Any) -> None:
        super().__init__()
        cfg = cfg or ModelConfig()
        if overrides:
            cfg = dataclasses.replace(cfg, **overrides)  # validated by ModelConfig.__post_init__
        self.cfg = cfg
        self.method, self.mu, self.iterations = cfg.method, cfg.mu, int(cfg.power_iterations)
        self.normalization, self.tau = cfg.normalization, float(cfg.tau)
        self.feature_norm, self.edge_balance = cfg.feature_norm, bool(cfg.edge_balance)
        self.edge_affinity = EdgeAffinity(edge_channels)
        self.gate = MatchGate()
        # learned weight of the rotation-homography position prior in Mp (beyond the paper)
        self.position_weight = nn.Parameter(torch.tensor(1.0))
        if cfg.normalization == "sinkhorn_dustbin":
            # logits are the gate's (an O(1) scale that Adam moves), so is the bin score
            self.bin_score = nn.Parameter(torch.tensor(0.0))
            self.dustbin_s_weight = nn.Parameter(torch.tensor(1.0))

    @property
    def uses_epipolar(self) -> bool:
        return METHODS[self.method][0]

    def epipolar(self, g1: ObjectGraph, g2: ObjectGraph, F: Optional[Tensor], method: Optional[str] = None,
                 mu: Optional[Union[float, str]] = None) -> Tuple[Optional[Tensor], Optional[Tensor]]:
        """(D, W) for the two graphs, or (None, None) when unused or F is None
        (``method`` / ``mu``: this call's, None = the matcher's own)."""
        if not METHODS[method or self.method][0] or F is None:
            return None, None
        b1 = g1.boxes.detach().to(torch.float64)
        b2 = g2.boxes.detach().to(torch.float64)
        D = epipolar_distance(torch.as_tensor(F, dtype=torch.float64), b1, b2, self.cfg.epipolar_norm)
        W = epipolar_weight(D, self.mu if mu is None else mu)
        return D.to(g1.node_feat.dtype), W.to(g1.node_feat.dtype)

    def _norm(self, x: Tensor) -> Tensor:
        return nn.functional.normalize(x, dim=1) if self.feature_norm == "l2" and x.shape[0] else x

    def log_weight(self, D: Optional[Tensor], W: Optional[Tensor],
                   mu: Optional[Union[float, str]] = None) -> Optional[Tensor]:
        """log W, computed from D (no underflow) when mu is a number."""
        mu = self.mu if mu is None else mu
        if D is None:
            return None
        if isinstance(mu, str):
            return torch.log(W.clamp_min(1e-30)).clamp_min(LOG_W_FLOOR)
        return (-(D ** 2) / (2.0 * float(mu) ** 2)).clamp_min(LOG_W_FLOOR)

    def position_log_weight(self, g1: ObjectGraph, g2: ObjectGraph, H: Optional[Tensor],
                            mu: Optional[Union[float, str]] = None) -> Optional[Tensor]:
        """log W^H = -D_H^2 / 2 mu^2 of the rotation-homography prior, or None (off / no H)."""
        if H is None or self.cfg.position_prior != "homography" or g1.num_nodes == 0 or g2.num_nodes == 0:
            return None
        mu = self.mu if mu is None else mu
        mu = 2.0 if isinstance(mu, str) else float(mu)
        Dh = homography_distance(torch.as_tensor(H, dtype=torch.float64), g1.boxes.detach().double(),
                                 g2.boxes.detach().double(), self.cfg.epipolar_norm)
        return (-(Dh ** 2) / (2.0 * mu * mu)).clamp_min(LOG_W_FLOOR).to(g1.node_feat.dtype)

    def gate_logits(self, g1: ObjectGraph, g2: ObjectGraph, D: Optional[Tensor], W: Optional[Tensor],
                    log_wh: Optional[Tensor] = None, mu: Optional[Union[float, str]] = None) -> Tensor:
        a1 = g1.node_feat if g1.appearance is None else g1.appearance
        a2 = g2.node_feat if g2.appearance is None else g2.appearance
        if a1.shape[0] == 0 or a2.shape[0] == 0:
            return a1.new_zeros((a1.shape[0], a2.shape[0])) + 0.0 * self.gate.b
        cos = nn.functional.normalize(a1, dim=1) @ nn.functional.normalize(a2, dim=1).t()
        return self.gate.logits(cos, self.log_weight(D, W, mu), log_wh)

    def assignment_scores(self, S: Tensor, Mp: Tensor, z: Tensor) -> Optional[Tensor]:
        """``log S + b_n log(Mp / max Mp) + b_g z`` (config ``assignment_node_weight`` b_n,
        ``assignment_gate_weight`` b_g), or None when both are 0 (the pairs come from S).

        The spectral vector spreads each node pair's score over its graph neighbours; on our
        benchmark that blurred the node affinity's own ranking (EGMNet-DT below ENN). The node
        term and the gate's logit (appearance cosine, epipolar and position terms) put it back."""
        bn, bg = float(self.cfg.assignment_node_weight), float(self.cfg.assignment_gate_weight)
        if (bn == 0.0 and bg == 0.0) or S.numel() == 0:
            return None
        A = torch.log(S.detach().clamp_min(1e-12))
        if bn:
            A = A + bn * torch.log(_max_normalize(Mp.detach()).clamp_min(1e-12))
        if bg:
            A = A + bg * z.detach()
        return A

    def forward(self, g1: ObjectGraph, g2: ObjectGraph, F: Optional[Tensor] = None,
                H: Optional[Tensor] = None, method: Optional[str] = None,
                mu: Optional[Union[float, str]] = None) -> MatchOutput:
        """``H``: rotation homography keyframe -> live (small baselines, ``position_prior``);
        ``method`` / ``mu``: this call's (None: the matcher's own, from its config)."""
        method = method or self.method
        mu_g = self.mu if mu is None else mu  # the gate's and the position prior's
        mu_a = float(self.cfg.affinity_mu) if float(self.cfg.affinity_mu) > 0 else mu_g  # Mp's epipolar weight
        D, W = self.epipolar(g1, g2, F, method, mu_a)
        Wg = W if (W is None or mu_a == mu_g) else epipolar_weight(D.double(), mu_g).to(W.dtype)
        log_wh = self.position_log_weight(g1, g2, H, mu_g)
        Wn = W
        if log_wh is not None:  # position prior: (W^H) ** w_p with a learned weight w_p
            wh = torch.exp(self.position_weight.clamp_min(0.0) * log_wh)
            Wn = wh if W is None else W * wh
        Mp = node_affinity(self._norm(g1.node_feat), self._norm(g2.node_feat), Wn)
        if METHODS[method][1]:
            Me = self.edge_affinity(self._norm(g1.edge_feat), self._norm(g2.edge_feat))
            if self.edge_balance and Me.numel():
                # each node pair (i, a) collects deg(i) * deg(a) edge terms but one node term:
                # divide by the mean count, n m / (p q), so neither term swamps the other
                Me = Me * (g1.num_nodes * g2.num_nodes / float(Me.shape[0] * Me.shape[1]))
            v = spectral_matching(Mp, Me, g1.edges, g2.edges, self.iterations)
        else:
            v = Mp
        S = _max_normalize(v)
        z = self.gate_logits(g1, g2, D, Wg, log_wh, mu_g)
        out = MatchOutput(S=S, D=D, W=W, gate_logits=z, P=torch.sigmoid(z))
        if METHODS[method][1]:
            out.A = self.assignment_scores(S, Mp, z)
        if self.normalization == "sinkhorn_dustbin":
            out.log_assignment = log_sinkhorn_dustbin(z + self.dustbin_s_weight * S, self.bin_score,
                                                      self.cfg.sinkhorn_iterations)
            out.S = out.log_assignment[:-1, :-1].exp()
            out.P = out.S
        return out


def match_confidence(S: Tensor, kind: str = "softmax", tau: float = 50.0, P: Optional[Tensor] = None) -> Tensor:
    """Confidence compared with gamma at inference.

    ``"gate"``: the gate probability ``P`` (absolute, the default). ``"raw"``: S
    itself. ``"softmax"``: ``min(R12, R21)`` with the row / column softmax of ``tau * S`` that L_gm trains (the paper reads S as these two
    probability matrices); it is the probability, both ways, that the pair is the
    match. Row and column argmax are the same for S and R, only the scale differs.
    """
    if kind == "gate":
        if P is None:
            raise ValueError("confidence 'gate' needs the gate probabilities P")
        return P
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
