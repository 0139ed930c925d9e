"""Keyframes: one encoding per content, and the store bounded by memory (real shipped model, no rclpy)."""
from __future__ import annotations

import numpy as np
import pytest

from objcd_ros.geometry.synthetic import intrinsics, render, street_scene
from objcd_ros.pipeline import ChangePipeline, load_model
from objcd_ros.pipeline.core import PipelineConfig
from objcd_ros.pipeline.frame import ExternalDetections, Frame
from objcd_ros.pipeline.keyframes import keyframe_nbytes

W, H = 320, 180
K = intrinsics(W, H, 70.0)


@pytest.fixture(scope="module")
def model():
    import torch

    torch.set_num_threads(1)
    return load_model(warn=lambda s: None).model


def _frame(k: int, image: np.ndarray) -> Frame:
    boxes = np.array([[20, 40, 80, 150], [110, 30, 160, 120]], np.float32)
    return Frame(10**9 * k, "map", image, K, np.eye(4), ExternalDetections(boxes, ["sign", "pole"], np.ones(2)))


def test_the_same_keyframe_again_is_not_encoded_again(model):
    img = render(street_scene(np.random.default_rng(3)), K, np.eye(4), (W, H))
    pipe = ChangePipeline(model, PipelineConfig(detection_source="external"))
    a = pipe.add_keyframe(_frame(1, img))
    b = pipe.add_keyframe(_frame(1, img.copy()))  # same id, same content: a latched re-delivery
    assert b is a and b.reused and pipe.keyframes_encoded == 1
    changed = img.copy()
    changed[0, 0, 0] ^= 1
    c = pipe.add_keyframe(_frame(1, changed))  # same id, new content: encoded, replaces it
    assert c is not a and not c.reused and pipe.keyframes_encoded == 2 and len(pipe.store) == 1


def test_the_store_is_bounded_by_memory_as_well_as_by_count(model):
    img = render(street_scene(np.random.default_rng(3)), K, np.eye(4), (W, H))
    probe = ChangePipeline(model, PipelineConfig(detection_source="external")).add_keyframe(_frame(0, img))
    per_kf = keyframe_nbytes(probe)
    assert img.nbytes < per_kf < img.nbytes + 2**20  # the image plus an encoding of two objects
    pipe = ChangePipeline(model, PipelineConfig(detection_source="external", keyframe_capacity=100,
                                                keyframe_max_bytes=int(2.5 * per_kf)))
    for k in range(5):
        pipe.add_keyframe(_frame(k + 1, img))
    assert len(pipe.store) == 2 and pipe.store.evicted == 3 and pipe.store.nbytes <= 2.5 * per_kf
    assert [kf.frame.stamp_ns for kf in pipe.store.keyframes()] == [4 * 10**9, 5 * 10**9]  # the newest kept
