"""The typed pair sample shared by the generator, the writer and the loader."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np


@dataclass
class PairSample:
    """One annotated image pair: view 0 = map keyframe (t0), view 1 = live frame (t1).

    Per view ``v`` in {0, 1}: ``image{v}`` (H, W, 3) uint8 BGR; ``boxes{v}`` (N, 4)
    float32 ``x1, y1, x2, y2`` in pixel-edge coordinates (a box covering pixel
    columns 3..7 has x1 = 3, x2 = 8); ``labels{v}`` (N,) int64 indices into
    ``categories``; ``ids{v}`` (N,) int64 instance ids (the same physical place
    has the same id in both views; -1 when unknown); ``changed{v}`` (N,) bool;
    optional ``instances{v}`` (H, W) int32 id map (0 = none), ``change_mask{v}``
    (H, W) bool, ``depth{v}`` (H, W) float32 metres (0 = unknown). ``matches``
    (M, 2) int64 are index pairs (i in view 0, j in view 1) of the same object;
    objects in no pair are unmatched (the paper's (i, phi) pairs).
    """

    pair_id: str
    image0: np.ndarray
    image1: np.ndarray
    boxes0: np.ndarray
    boxes1: np.ndarray
    labels0: np.ndarray
    labels1: np.ndarray
    changed0: np.ndarray
    changed1: np.ndarray
    matches: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: Optional[np.ndarray] = None
    F: Optional[np.ndarray] = None
    ids0: Optional[np.ndarray] = None
    ids1: Optional[np.ndarray] = None
    instances0: Optional[np.ndarray] = None
    instances1: Optional[np.ndarray] = None
    change_mask0: Optional[np.ndarray] = None
    change_mask1: Optional[np.ndarray] = None
    depth0: Optional[np.ndarray] = None
    depth1: Optional[np.ndarray] = None
    set_id: Optional[int] = None
    scene_id: Optional[str] = None
    categories: tuple[str, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)
    # format version 2 (None when the data has none): per object why it is unmatched
    # ("" for matched objects, else one of out_of_view / occluded / too_small / removed /
    # added); ignore regions: (K, 4) float32 boxes of objects visible below the
    # annotation threshold, and their instance ids (K,) int64
    reasons0: Optional[tuple[str, ...]] = None
    reasons1: Optional[tuple[str, ...]] = None
    ignore0: Optional[np.ndarray] = None
    ignore1: Optional[np.ndarray] = None
    ignore_ids0: Optional[np.ndarray] = None
    ignore_ids1: Optional[np.ndarray] = None

    @property
    def match_changed(self) -> np.ndarray:
        """(M,) bool: whether each matched pair changed (replaced object)."""
        if len(self.matches) == 0:
            return np.zeros(0, dtype=bool)
        return self.changed0[self.matches[:, 0]] | self.changed1[self.matches[:, 1]]

    def match_matrix(self) -> np.ndarray:
        """(n, m) float32 ground-truth assignment matrix (1 for matched pairs)."""
        S = np.zeros((len(self.boxes0), len(self.boxes1)), dtype=np.float32)
        if len(self.matches):
            S[self.matches[:, 0], self.matches[:, 1]] = 1.0
        return S

    def unmatched(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices of unmatched objects in view 0 and in view 1."""
        m0 = np.ones(len(self.boxes0), bool)
        m1 = np.ones(len(self.boxes1), bool)
        if len(self.matches):
            m0[self.matches[:, 0]] = False
            m1[self.matches[:, 1]] = False
        return np.flatnonzero(m0), np.flatnonzero(m1)
