"""One input frame of the pipeline (numpy only) and its optional external detections."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np


@dataclass
class ExternalDetections:
    """Boxes from a detector the user already runs (e.g. a vision_msgs/Detection2DArray).

    ``boxes`` (N, 4) float32 xyxy pixels of the frame's image, ``class_names`` N
    strings (the ``class_id`` of the best hypothesis), ``scores`` (N,) float32.
    """

    boxes: np.ndarray
    class_names: List[str]
    scores: np.ndarray

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, np.float32).reshape(-1, 4)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        self.class_names = [str(c) for c in self.class_names]
        if not (len(self.boxes) == len(self.scores) == len(self.class_names)):
            raise ValueError(f"{len(self.boxes)} boxes, {len(self.scores)} scores and "
                             f"{len(self.class_names)} class names")
        if not np.all(np.isfinite(self.boxes)) or not np.all(np.isfinite(self.scores)):
            raise ValueError("external detections contain NaN or Inf")

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def top(self, k: int) -> "ExternalDetections":
        """The k highest-scoring detections (all of them if there are fewer)."""
        if len(self) <= k:
            return self
        keep = np.sort(np.argsort(-self.scores, kind="stable")[:k])
        return ExternalDetections(self.boxes[keep], [self.class_names[i] for i in keep], self.scores[keep])


@dataclass
class Frame:
    """A live frame or a map keyframe.

    ``image``: HxWx3 uint8 BGR; ``K``: 3x3 pinhole intrinsics or None;
    ``pose``: 4x4 ``T_map_cam`` of the camera optical frame in the map frame, or
    None; ``detections``: external detections (used when the pipeline's detection
    source is ``external``). ``stamp_ns`` and ``frame_id`` come from the image header.
    """

    stamp_ns: int
    frame_id: str
    image: np.ndarray
    K: Optional[np.ndarray] = None
    pose: Optional[np.ndarray] = None
    detections: Optional[ExternalDetections] = None
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError("Frame.image must be an HxWx3 uint8 BGR array, got "
                             f"{getattr(img, 'shape', None)} {getattr(img, 'dtype', type(img).__name__)}")
        if img.shape[0] == 0 or img.shape[1] == 0:
            raise ValueError(f"Frame.image is empty: {img.shape}")
        if self.K is not None:
            self.K = np.asarray(self.K, np.float64).reshape(3, 3)
        if self.pose is not None:
            self.pose = np.asarray(self.pose, np.float64).reshape(4, 4)

    @property
    def size(self) -> Tuple[int, int]:
        """(height, width) of the image."""
        return int(self.image.shape[0]), int(self.image.shape[1])
