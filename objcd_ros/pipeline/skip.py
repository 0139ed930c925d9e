"""Why a frame produced no result: one fixed set of reason codes, shared by the
pipeline, the message converters, the node and replay (diagnostics count them).

| code | meaning |
|---|---|
| ``bad_image`` | image message unusable: unknown encoding, wrong step, truncated buffer, zero size, undecodable compressed data or a compressed format whose size cannot be checked |
| ``image_too_large`` | the image has (or its compressed header claims) more than ``max_image_pixels`` pixels: refused before decoding |
| ``bad_camera_info`` | CameraInfo unusable: NaN / Inf / zero / non-positive focal lengths in K |
| ``camera_info_mismatch`` | CameraInfo width/height disagree with the image |
| ``bad_pose`` | PoseStamped with NaN / Inf, or a zero quaternion |
| ``bad_detections`` | external detections unusable (NaN, negative size) |
| ``missing_detections`` | detection source ``external`` but the frame has no detections |
| ``no_keyframe`` | the keyframe store is empty |
| ``no_keyframe_near`` | poses exist but no keyframe is within the association thresholds |
| ``unpaired`` | (node) an image whose camera_info / pose / detections never arrived within the tolerance |
| ``queue_dropped`` | (node) replaced by a newer frame before the worker took it (latest frame wins) |
| ``inactive`` | (node) frame arrived while the pipeline was not ready (e.g. no model) |
| ``model_error`` | the model raised on this frame (the message says what) |
| ``bad_chunk`` | (replay) the image is in an MCAP chunk of the bag that fails its CRC check, does not decompress, is larger than ``max_chunk_bytes`` or has a damaged record (its message index knows the image) |
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class SkipReason(str, Enum):
    BAD_IMAGE = "bad_image"
    IMAGE_TOO_LARGE = "image_too_large"
    BAD_CAMERA_INFO = "bad_camera_info"
    CAMERA_INFO_MISMATCH = "camera_info_mismatch"
    BAD_POSE = "bad_pose"
    BAD_DETECTIONS = "bad_detections"
    MISSING_DETECTIONS = "missing_detections"
    NO_KEYFRAME = "no_keyframe"
    NO_KEYFRAME_NEAR = "no_keyframe_near"
    UNPAIRED = "unpaired"
    QUEUE_DROPPED = "queue_dropped"
    INACTIVE = "inactive"
    MODEL_ERROR = "model_error"
    BAD_CHUNK = "bad_chunk"


class InputError(ValueError):
    """A message that cannot become a Frame; ``reason`` is its SkipReason."""

    def __init__(self, reason: SkipReason, message: str) -> None:
        super().__init__(message)
        self.reason = SkipReason(reason)


@dataclass
class Skip:
    """``ChangePipeline.process`` output when no result could be made."""

    stamp_ns: int
    frame_id: str
    reason: SkipReason
    detail: str = ""
    ok: bool = False

    def __str__(self) -> str:
        return f"{self.reason.value}: {self.detail}" if self.detail else self.reason.value
