"""The paper's matching accuracy (section 5.2), unmatched (i, phi) pairs included.

Every object of either graph belongs to exactly one pair of a matching: a
matched pair (i, j), an unmatched (i, phi) of G1 or an unmatched (phi, j) of G2.
Accuracy = |{p in P : p in P_gt}| / |P| with P the predicted pairs, so a
perfect prediction scores 1 and every wrong or missing match costs.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

Pairs = Iterable[tuple[int, int]]


def _pair_set(matches: Pairs, n: int, m: int, what: str) -> set[tuple[int, int]]:
    """All pairs of a matching, with -1 standing for phi."""
    arr = np.asarray(list(matches) if not isinstance(matches, np.ndarray) else matches, dtype=np.int64)
    arr = arr.reshape(-1, 2)
    if len(arr) and (arr[:, 0].min() < 0 or arr[:, 0].max() >= n or arr[:, 1].min() < 0 or arr[:, 1].max() >= m):
        raise ValueError(f"{what} matches index outside 0..{n - 1} / 0..{m - 1}")
    if len(set(arr[:, 0].tolist())) != len(arr) or len(set(arr[:, 1].tolist())) != len(arr):
        raise ValueError(f"{what} matches are not one-to-one")
    pairs = {(int(i), int(j)) for i, j in arr}
    used0 = {i for i, _ in pairs}
    used1 = {j for _, j in pairs}
    pairs |= {(i, -1) for i in range(n) if i not in used0}
    pairs |= {(-1, j) for j in range(m) if j not in used1}
    return pairs


def matching_counts(pred: Pairs, gt: Pairs, n: int, m: int) -> tuple[int, int]:
    """(correct, total) predicted pairs for graphs of ``n`` and ``m`` nodes."""
    p = _pair_set(pred, n, m, "predicted")
    g = _pair_set(gt, n, m, "ground-truth")
    return len(p & g), len(p)


def matching_accuracy(pred: Pairs, gt: Pairs, n: int, m: int) -> float:
    """Accuracy of one image pair (1.0 for two empty graphs)."""
    correct, total = matching_counts(pred, gt, n, m)
    return correct / total if total else 1.0


class AccuracyMeter:
    """Accumulates (correct, total) over image pairs; ``value`` is the dataset accuracy."""

    def __init__(self) -> None:
        self.correct = 0
        self.total = 0

    def update(self, pred: Pairs, gt: Pairs, n: int, m: int) -> None:
        c, t = matching_counts(pred, gt, n, m)
        self.correct += c
        self.total += t

    @property
    def value(self) -> float:
        return self.correct / self.total if self.total else float("nan")
