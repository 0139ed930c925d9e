"""Training pairs for ``OBJCDNet.forward`` from dataset samples (duck-typed ``PairSample``).

View 0 of a sample is the map keyframe, view 1 the live frame (the project's
convention), so F is taken as stored or computed from K0, K1 and T_0to1.
"""
from __future__ import annotations

from typing import Any, Dict

import numpy as np
import torch

from ..geometry import fundamental_from_poses
from ..model.objcdnet import image_to_tensor


def training_pair(sample: Any) -> Dict[str, Any]:
    """The pair dict of ``OBJCDNet.forward`` for one ``objcd_ros.data.PairSample``.

    Raises ValueError when the sample has neither F nor a pose to compute it from.
    """
    F = getattr(sample, "F", None)
    if F is None:
        if getattr(sample, "T_0to1", None) is None:
            raise ValueError(f"pair {getattr(sample, 'pair_id', '?')}: no F and no T_0to1")
        F = fundamental_from_poses(sample.K0, sample.K1, sample.T_0to1)
    matches = np.asarray(sample.matches, np.int64).reshape(-1, 2)
    if len(matches):
        changed = np.asarray(sample.changed0, bool)[matches[:, 0]] | np.asarray(sample.changed1, bool)[matches[:, 1]]
    else:
        changed = np.zeros(0, bool)
    out = {
        "keyframe_image": image_to_tensor(sample.image0), "live_image": image_to_tensor(sample.image1),
        "keyframe_boxes": torch.as_tensor(np.asarray(sample.boxes0, np.float32)).reshape(-1, 4),
        "live_boxes": torch.as_tensor(np.asarray(sample.boxes1, np.float32)).reshape(-1, 4),
        "keyframe_labels": torch.as_tensor(np.asarray(sample.labels0, np.int64)),
        "live_labels": torch.as_tensor(np.asarray(sample.labels1, np.int64)),
        "F": torch.as_tensor(np.asarray(F, np.float64)),
        "matches": torch.as_tensor(matches), "unchanged": torch.as_tensor((~changed).astype(np.float32)),
    }
    T = getattr(sample, "T_0to1", None)
    if T is not None:  # rotation homography and baseline, for the optional position prior
        from ..model.matching import rotation_homography

        out["H"] = torch.as_tensor(rotation_homography(sample.K0, sample.K1, T))
        out["baseline"] = float(np.linalg.norm(np.asarray(T, np.float64)[:3, 3]))
    for v, side in ((0, "keyframe"), (1, "live")):
        inst = getattr(sample, f"instances{v}", None)
        ids = getattr(sample, f"ids{v}", None)
        if inst is not None and ids is not None:  # instance masks (OBJ-CDSegNet), when the sample has them
            out[f"{side}_masks"] = torch.as_tensor(np.stack([inst == i for i in ids]).astype(np.uint8)
                                                   if len(ids) else np.zeros((0,) + inst.shape, np.uint8))
    return out
