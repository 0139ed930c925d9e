"""Change detection network: change attention beta and contrastive feature distance."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from .change_combiner import ChangeCombiner

#: what a projection head's probability is computed from (``change_features``)
CHANGE_FEATURES = ("distance", "difference")


@dataclass
class ChangeOutput:
    """Per matched pair: change attention maps (K, h, w), unit-length attended features (K, C), distance (K,)
    and, for a head with a calibrated output, the probability that the pair changed (K,; NaN otherwise)."""

    beta1: Tensor
    beta2: Tensor
    c1: Tensor
    c2: Tensor
    distance: Tensor
    probability: Optional[Tensor] = None
    raw: Optional[Tensor] = None  # the calibrated head's score before ``logit`` (d, or the difference MLP's)

    def score(self, kind: str) -> Tensor:
        """What ``change_threshold`` is compared with: ``distance`` or ``probability``."""
        if kind == "probability":
            if self.probability is None:
                raise ValueError("change_score: probability needs a change head with a calibrated output "
                                 "(change_head: projection)")
            return self.probability
        return self.distance


class ChangeNet(nn.Module):
    """``beta_v = softmax_ij(conv2(conv1([O_v; O_1 - O_2])))``, ``c_v = sum beta_v O_v``,
    ``d = ||c_1 - c_2||^2`` with c_1, c_2 scaled to unit length (ours: d lies in [0, 4]
    whatever the feature scale, so the margin 0.1 and the threshold 0.05 keep one meaning).

    conv1 (3x3, then ReLU) and conv2 (1x1 to one channel) are shared by both views.
    This is the paper's head (``change_head: paper``); ``ProjectionChangeNet`` is ours.
    """

    def __init__(self, channels: int, hidden: int = 64, kernel: int = 3) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(2 * channels, hidden, kernel, padding=kernel // 2)
        self.conv2 = nn.Conv2d(hidden, 1, 1)

    def _beta(self, O: Tensor, diff: Tensor) -> Tensor:
        logits = self.conv2(torch.relu(self.conv1(torch.cat([O, diff], 1))))  # (K, 1, h, w)
        K, _, h, w = logits.shape
        return torch.softmax(logits.reshape(K, h * w), 1).reshape(K, h, w)

    def _empty(self, O1: Tensor) -> ChangeOutput:
        K, C, h, w = O1.shape
        z = O1.new_zeros((0, h, w))
        return ChangeOutput(z, z, O1.new_zeros((0, C)), O1.new_zeros((0, C)), O1.new_zeros((0,)), O1.new_zeros((0,)))

    def forward(self, O1: Tensor, O2: Tensor, P1: Optional[Tensor] = None, P2: Optional[Tensor] = None,
                B1: Optional[Tensor] = None, B2: Optional[Tensor] = None) -> ChangeOutput:
        """B1, B2: the objects' boxes (K, 4), used only by a projection head with a combiner."""
        _check_shapes(O1, O2)
        if O1.shape[0] == 0:
            return self._empty(O1)
        diff = O1 - O2
        b1, b2 = self._beta(O1, diff), self._beta(O2, diff)
        c1 = nn.functional.normalize(torch.einsum("khw,kchw->kc", b1, O1), dim=1)
        c2 = nn.functional.normalize(torch.einsum("khw,kchw->kc", b2, O2), dim=1)
        return ChangeOutput(b1, b2, c1, c2, ((c1 - c2) ** 2).sum(1))


class ProjectionChangeNet(ChangeNet):
    """Ours (issue 16): the paper's change attention and distance on a LEARNED projection of the
    RoI features, optionally with the object's own pixels, and a calibrated probability.

    ``Q_v = proj(O_v)`` (1x1 conv C -> D, ReLU, 1x1 conv D -> D; the frozen detector's FPN
    features are trained to tell categories apart, not two sign faces of one category);
    ``beta_v`` as the paper's on ``[Q_v; Q_1 - Q_2]`` but with a 1x1 first convolution; ``c_v = sum beta_v Q_v``; with
    ``pixels`` a small CNN embeds the object's RoIAligned, per-object contrast-normalised
    RGB patch (``roi_pixels``) and its vector is concatenated before the unit-length scaling;
    ``d = ||c_1 - c_2||^2`` in [0, 4]. The probability of a change is ``p = sigmoid(w_d z + b_d)``
    with ``z = d`` (``features: distance``) or, with ``features: difference``, z the output of a
    small MLP on ``[(c_1 - c_2)^2, c_1 * c_2, d]`` (its input symmetric in c_1, c_2); ``w_d``, ``b_d``
    are trained with a class-balanced BCE and refit on validation. ``dropout`` (training only)
    drops channels of the embedded vectors. With ``combiner`` (``change_combiner: logistic``) the
    probability is instead the ``ChangeCombiner``'s on d, the boxes and the pixel patches (``logit``,
    what training uses, stays the head's own).
    """

    def __init__(self, channels: int, hidden: int = 64, dim: int = 128, pixels: bool = False,
                 features: str = "distance", dropout: float = 0.0, combiner: bool = False) -> None:
        super().__init__(dim, hidden, kernel=1)  # 1x1: the CPU budget of issue 16 (a 3x3 cost 5x the time)
        if features not in CHANGE_FEATURES:
            raise ValueError(f"change features must be one of {CHANGE_FEATURES}, got {features!r}")
        self.proj = nn.Sequential(nn.Conv2d(channels, dim, 1), nn.ReLU(), nn.Conv2d(dim, dim, 1))
        self.pixel_net = None
        if pixels:
            self.pixel_net = nn.Sequential(
                nn.Conv2d(3, 16, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(32, dim // 2, 3, padding=1), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        width = dim + (dim // 2 if pixels else 0)
        self.diff_net = None
        if features == "difference":
            self.diff_net = nn.Sequential(nn.Linear(2 * width + 1, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        start = (8.0, -4.0) if features == "distance" else (1.0, 0.0)
        self.w_d = nn.Parameter(torch.tensor(start[0]))
        self.b_d = nn.Parameter(torch.tensor(start[1]))
        if combiner and not pixels:
            raise ValueError("the change combiner compares the objects' pixels: it needs change_pixels")
        self.combiner = ChangeCombiner() if combiner else None

    def logit(self, raw: Tensor) -> Tensor:
        """The calibrated logit of the raw score (``ChangeOutput.raw``: d, or the difference MLP's)."""
        return self.w_d * raw + self.b_d

    def _pixel_vector(self, P: Tensor) -> Tensor:
        mu = P.mean((1, 2, 3), keepdim=True)
        sd = P.std((1, 2, 3), keepdim=True).clamp_min(0.02)
        return self.pixel_net((P - mu) / sd)

    def _vectors(self, O1: Tensor, O2: Tensor, P1: Optional[Tensor], P2: Optional[Tensor]) -> tuple:
        """(beta1, beta2, v1, v2): the attention maps and the embedded vectors before unit scaling."""
        Q1, Q2 = self.proj(O1), self.proj(O2)
        diff = Q1 - Q2
        b1, b2 = self._beta(Q1, diff), self._beta(Q2, diff)
        v1 = torch.einsum("khw,kchw->kc", b1, Q1)
        v2 = torch.einsum("khw,kchw->kc", b2, Q2)
        if self.pixel_net is not None:
            if P1 is None or P2 is None:
                raise ValueError("this change head needs the objects' pixels (roi_pixels of both views)")
            v1 = torch.cat([v1, self._pixel_vector(P1)], 1)
            v2 = torch.cat([v2, self._pixel_vector(P2)], 1)
        return b1, b2, self.dropout(v1), self.dropout(v2)

    def forward(self, O1: Tensor, O2: Tensor, P1: Optional[Tensor] = None, P2: Optional[Tensor] = None,
                B1: Optional[Tensor] = None, B2: Optional[Tensor] = None) -> ChangeOutput:
        _check_shapes(O1, O2)
        if O1.shape[0] == 0:
            e = self._empty(self.proj(O1))
            return dataclasses.replace(e, raw=e.distance)
        b1, b2, v1, v2 = self._vectors(O1, O2, P1, P2)
        c1, c2 = nn.functional.normalize(v1, dim=1), nn.functional.normalize(v2, dim=1)
        d = ((c1 - c2) ** 2).sum(1)
        raw = d
        if self.diff_net is not None:
            raw = self.diff_net(torch.cat([(c1 - c2) ** 2, c1 * c2, d[:, None]], 1)).squeeze(1)
        if self.combiner is not None:
            return ChangeOutput(b1, b2, c1, c2, d, self.combiner(d, B1, B2, P1, P2), raw)
        return ChangeOutput(b1, b2, c1, c2, d, torch.sigmoid(self.logit(raw)), raw)


def build_change_net(channels: int, cfg) -> ChangeNet:
    """The change head a model config names (``change_head``)."""
    if cfg.change_head == "paper":
        return ChangeNet(channels, cfg.change_hidden)
    return ProjectionChangeNet(channels, cfg.change_hidden, cfg.change_dim, cfg.change_pixels, cfg.change_features,
                               combiner=cfg.change_combiner == "logistic")


def _check_shapes(O1: Tensor, O2: Tensor) -> None:
    if O1.shape != O2.shape:
        raise ValueError(f"paired RoI features differ in shape: {tuple(O1.shape)} vs {tuple(O2.shape)}")

def roi_pixels(image: Tensor, boxes: Tensor, size: int = 16) -> Tensor:
    """RoIAlign of the image itself (3xHxW, [0, 1]) at ``size`` x ``size`` per box (N, 4) xyxy pixels."""
    from torchvision.ops import roi_align

    if boxes.shape[0] == 0:
        return image.new_zeros((0, 3, size, size))
    return roi_align(image[None], [boxes.float()], output_size=size, spatial_scale=1.0, sampling_ratio=2,
                     aligned=True)


def pair_inputs(first: tuple, i: Tensor, second: tuple, j: Tensor) -> tuple:
    """The change head's inputs for object pairs (object ``i[k]`` of the first view, ``j[k]`` of the
    second): (O1, O2, pixels1, pixels2, boxes1, boxes2); each view is (RoI features (N, C, h, w), pixel
    patches or None[, boxes (N, 4) or None]); pixels / boxes are None unless both views have them."""
    (O1, P1), (O2, P2) = first[:2], second[:2]
    B1, B2 = (first[2] if len(first) > 2 else None), (second[2] if len(second) > 2 else None)
    pix = (None, None) if P1 is None or P2 is None else (P1[i], P2[j])
    box = (None, None) if B1 is None or B2 is None else (B1[i], B2[j])
    return (O1[i], O2[j]) + pix + box


def score_pairs(net: ChangeNet, kind: str, first: tuple, i: Sequence[int], second: tuple, j: Sequence[int]) -> Tensor:
    """The change head's score (``kind``: a model's ``cfg.change_score``, what its change threshold is
    compared with) for the pairs (``i[k]`` of the keyframe view ``first``, ``j[k]`` of the live view
    ``second``): one batch, no gradient; views as in ``pair_inputs``."""
    ii, jj = torch.as_tensor(list(i), dtype=torch.long), torch.as_tensor(list(j), dtype=torch.long)
    with torch.no_grad():
        return net(*pair_inputs(first, ii, second, jj)).score(kind)
