"""Change masks: per-object RoI maps (m = alpha * beta, or alpha alone) pasted into the image."""
from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as Fn
from torch import Tensor


def paste_masks(maps: Tensor, boxes: Tensor, image_size: Tuple[int, int], threshold: float = 0.5) -> np.ndarray:
    """Union of RoI maps (N, h, w) pasted at boxes (N, 4) xyxy pixels: (H, W) uint8 0/255.

    Each map is scaled to its maximum, resized bilinearly to the box and kept where
    it is >= ``threshold``. Boxes are clipped to the image; empty ones are skipped.
    """
    H, W = int(image_size[0]), int(image_size[1])
    out = np.zeros((H, W), np.uint8)
    maps = maps.detach().float().cpu()
    boxes = boxes.detach().float().cpu()
    for m, b in zip(maps, boxes):
        x0, y0 = int(np.floor(max(float(b[0]), 0.0))), int(np.floor(max(float(b[1]), 0.0)))
        x1, y1 = int(np.ceil(min(float(b[2]), W))), int(np.ceil(min(float(b[3]), H)))
        if x1 <= x0 or y1 <= y0:
            continue
        m = m / m.max().clamp_min(1e-12)
        r = Fn.interpolate(m[None, None], size=(y1 - y0, x1 - x0), mode="bilinear", align_corners=False)[0, 0]
        out[y0:y1, x0:x1][(r >= threshold).numpy()] = 255
    return out
