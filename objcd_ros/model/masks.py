"""Change masks: per-object RoI maps (m = alpha * beta, or alpha alone) pasted into the image."""
from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as Fn
from torch import Tensor


def paste_masks(maps: Tensor, boxes: Tensor, image_size: Tuple[int, int], threshold: float = 0.5) -> np.ndarray:
    """Union of RoI maps (N, h, w) pasted at boxes (N, 4) xyxy pixels: (H, W) uint8 0/255.

    Each map is scaled to its maximum, resized bilinearly to the whole box (as
    RoIAlign sampled it) and kept where it is >= ``threshold``; only the part of
    the box inside the image is pasted. Empty boxes are skipped.
    """
    H, W = int(image_size[0]), int(image_size[1])
    out = np.zeros((H, W), np.uint8)
    maps = maps.detach().float().cpu()
    boxes = boxes.detach().float().cpu()
    for m, b in zip(maps, boxes):
        bx0, by0 = int(np.floor(float(b[0]))), int(np.floor(float(b[1])))
        bx1, by1 = int(np.ceil(float(b[2]))), int(np.ceil(float(b[3])))
        x0, y0, x1, y1 = max(bx0, 0), max(by0, 0), min(bx1, W), min(by1, H)
        if x1 <= x0 or y1 <= y0:
            continue
        m = m / m.max().clamp_min(1e-12)
        r = Fn.interpolate(m[None, None], size=(by1 - by0, bx1 - bx0), mode="bilinear",
                           align_corners=False)[0, 0]
        r = r[y0 - by0:y1 - by0, x0 - bx0:x1 - bx0]
        out[y0:y1, x0:x1][(r >= threshold).numpy()] = 255
    return out
