"""Fit the match gate's three scalars on a validation split (ground-truth boxes).

The gate trains with the rest of the network, but on the training images; refitting
w_a, w_e and b by class-balanced logistic regression on held-out pairs makes
gamma = 0.5 a calibrated probability there.
"""
from __future__ import annotations

from typing import Iterable, Optional

import numpy as np
import torch

from ..model.gate import LOG_W_FLOOR, gate_loss, gate_targets


@torch.no_grad()
def gate_features(model, samples: Iterable) -> tuple:
    """(cos, log_w, position offset, pos, neg) flattened over the candidate pairs of every sample."""
    from ..geometry import fundamental_from_poses

    from ..geometry.homography import rotation_homography

    cos_l, lw_l, off_l, pos_l, neg_l = [], [], [], [], []
    k = model.cfg.gate_negatives
    for s in samples:
        kv = model.encode(s.image0, boxes=s.boxes0, labels=s.labels0)
        lv = model.encode(s.image1, boxes=s.boxes1, labels=s.labels1)
        n, m = len(s.boxes0), len(s.boxes1)
        if n == 0 or m == 0:
            continue
        F = s.F if s.F is not None else (None if s.T_0to1 is None else fundamental_from_poses(s.K0, s.K1, s.T_0to1))
        mt = model.matcher
        D, W = mt.epipolar(kv.graph, lv.graph, None if F is None else torch.as_tensor(F))
        a1 = torch.nn.functional.normalize(kv.graph.appearance, dim=1)
        a2 = torch.nn.functional.normalize(lv.graph.appearance, dim=1)
        cos = a1 @ a2.t()
        lw = mt.log_weight(D, W)
        lw = torch.zeros_like(cos) if lw is None else lw.to(cos.dtype)
        H = None if s.T_0to1 is None else rotation_homography(s.K0, s.K1, s.T_0to1, model.cfg.homography_max_baseline)
        lwh = mt.position_log_weight(kv.graph, lv.graph, None if H is None else torch.as_tensor(H))
        off = torch.zeros_like(cos) if lwh is None else mt.gate.w_h.detach() * lwh.to(cos.dtype)
        z = mt.gate.logits(cos, None if D is None else lw) + off
        pos, neg = gate_targets(n, m, torch.as_tensor(s.matches).reshape(-1, 2), z, k)
        cos_l.append(cos.flatten())
        lw_l.append(lw.flatten())
        off_l.append(off.flatten())
        pos_l.append(pos.flatten())
        neg_l.append(neg.flatten())
    if not cos_l:
        raise ValueError("no validation pair with objects in both views to calibrate the gate on")
    return torch.cat(cos_l), torch.cat(lw_l), torch.cat(off_l), torch.cat(pos_l), torch.cat(neg_l)


def calibrate_gate(model, samples: Iterable, steps: int = 300) -> dict:
    """Refit ``model.matcher.gate`` in place; returns before/after balanced losses and the scalars."""
    cos, lw, off, pos, neg = gate_features(model, samples)
    g = model.matcher.gate
    uses_e = model.matcher.uses_epipolar
    params = torch.nn.Parameter(torch.stack([g.w_a.detach(), g.w_e.detach(), g.b.detach()]).clone())
    opt = torch.optim.Adam([params], lr=0.05)

    def loss_of(p: torch.Tensor) -> torch.Tensor:
        z = p[0] * cos + p[2] + off + (p[1] * lw.clamp_min(LOG_W_FLOOR) if uses_e else 0.0)
        return gate_loss(z, pos, neg)

    before = float(loss_of(params).detach())
    for _ in range(steps):
        opt.zero_grad()
        loss = loss_of(params)
        loss.backward()
        opt.step()
    after = float(loss_of(params).detach())
    if after < before:
        with torch.no_grad():
            g.w_a.copy_(params[0])
            g.w_e.copy_(params[1])
            g.b.copy_(params[2])
    return {"gate_loss_before": before, "gate_loss_after": min(after, before), "w_a": float(g.w_a.detach()),
            "w_e": float(g.w_e.detach()), "b": float(g.b.detach()), "positives": int(pos.sum()), "negatives": int(neg.sum())}


def calibrate_on(model, root, limit: Optional[int] = None) -> dict:
    """Calibrate on (the first ``limit`` pairs of) a dataset folder."""
    from ..data.dataset import load_dataset

    ds = load_dataset(root, load_depth=False)
    n = len(ds) if limit is None else min(limit, len(ds))
    idx = np.linspace(0, len(ds) - 1, n).round().astype(int) if n else []
    return calibrate_gate(model, (ds[int(i)] for i in idx))
