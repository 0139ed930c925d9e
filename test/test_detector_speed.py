"""Speed changes of issue 16 item 4 keep the results: one backbone pass for several encodings of an
image (``objcd eval``), the channels-last backbone at inference, no mode walk for a model already in
eval mode, the RPN proposal settings, and the cached message definitions of the bag typestore."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def shipped_and_frame():
    from objcd_ros.data.generator import SynthConfig, generate_pairs
    from objcd_ros.model import default_weights_path, load_default

    if not default_weights_path().is_file():
        pytest.skip("no shipped model in this tree")
    torch.set_num_threads(1)
    s = next(iter(generate_pairs(2, 1, (2,), SynthConfig(width=640, height=360, town=2), 100000)))
    return load_default(), s


def _same(a, b) -> None:
    assert torch.equal(a.boxes, b.boxes) and torch.equal(a.labels, b.labels) and torch.equal(a.scores, b.scores)
    assert torch.allclose(a.O, b.O, atol=1e-6) and torch.allclose(a.graph.node_feat, b.graph.node_feat, atol=1e-6)
    assert torch.equal(a.graph.edges, b.graph.edges)


def test_encode_several_equals_one_encode_per_view(shipped_and_frame):
    from objcd_ros.train.evaluate import low_threshold

    model, s = shipped_and_frame
    low = low_threshold(model, 0.05)
    det_low, gt, det_own = model.encode_several(s.image1, [(s.boxes1, s.labels1, None), 0.6], low)
    assert len(det_low.boxes) > len(det_own.boxes) > 0  # the frame has detections above and below 0.6
    _same(det_low, model.encode(s.image1, settings=low))
    _same(gt, model.encode(s.image1, boxes=s.boxes1, labels=s.labels1))
    keep = (det_low.scores >= 0.6).numpy()
    _same(det_own, model.encode(s.image1, boxes=det_low.boxes[keep].numpy(), labels=det_low.labels[keep].numpy(),
                                scores=det_low.scores[keep].numpy()))
    with pytest.raises(ValueError, match="labels"):
        model.encode_several(s.image1, [(s.boxes1, s.labels1[:1], None)])


def test_channels_last_backbone_gives_the_same_features(shipped_and_frame):
    from objcd_ros.model.objcdnet import image_to_tensor

    model, s = shipped_and_frame
    det = model.detector.eval()
    with torch.no_grad():
        dpass = det([image_to_tensor(s.image1)], detect=False)  # channels-last inside (eval mode)
        batch, _ = det.rcnn.transform([image_to_tensor(s.image1)])
        plain = det.rcnn.backbone(batch.tensors.contiguous())
    assert next(iter(dpass.features.values())).is_contiguous(memory_format=torch.channels_last)
    for k, v in plain.items():
        assert torch.allclose(dpass.features[k], v, rtol=1e-4, atol=1e-4 * float(v.abs().max())), k


def test_inference_leaves_an_eval_model_as_it_is_and_restores_a_training_one(shipped_and_frame):
    model, s = shipped_and_frame
    model.eval()
    model.detector.rcnn.rpn.training = True  # a child in train mode: inference still runs all in eval mode
    model.encode(s.image1)
    assert not model.training and not model.detector.rcnn.rpn.training
    model.train()
    model.encode(s.image1)
    assert model.training and model.detector.rcnn.rpn.training
    model.eval()
    seen = []
    hook = model.detector.rcnn.rpn.register_forward_pre_hook(lambda m, a: seen.append(m.training))
    try:
        model.encode(s.image1)
    finally:
        hook.remove()
    assert seen == [False]


def test_rpn_proposal_settings_reach_the_detector_and_are_checked():
    from objcd_ros.model import ModelConfig, OBJCDNet

    base = ModelConfig(backbone="tiny", min_size=96, max_size=160)
    rpn = OBJCDNet(base).detector.rcnn.rpn
    assert (rpn._pre_nms_top_n["testing"], rpn._post_nms_top_n["testing"]) == (300, 100)  # the defaults
    cfg = dataclasses.replace(base, rpn_pre_nms_test=500, rpn_post_nms_test=250)
    model = OBJCDNet(cfg).eval()
    rpn = model.detector.rcnn.rpn
    assert (rpn._pre_nms_top_n["testing"], rpn._post_nms_top_n["testing"]) == (500, 250)
    img = np.random.default_rng(0).integers(0, 255, (120, 200, 3), np.uint8)
    from objcd_ros.model.objcdnet import image_to_tensor

    with torch.no_grad():
        det = model.detector
        batch, _ = det.rcnn.transform([image_to_tensor(img)])
        props, _ = det.rcnn.rpn(batch, det.rcnn.backbone(batch.tensors))
    assert 100 < len(props[0]) <= 250  # more than the old fixed 100
    with pytest.raises(ValueError, match="rpn_post_nms_test"):
        dataclasses.replace(base, rpn_post_nms_test=-1)
    with pytest.raises(ValueError, match="rpn_pre_nms_test"):
        dataclasses.replace(base, rpn_pre_nms_test=10**6)


def test_typestores_are_separate_but_share_the_parsed_definitions():
    from objcd_ros.bags.typestore import _parsed_types, typestore

    a, b = typestore(), typestore()
    assert a is not b  # a reader registers a bag's own types into its store
    for t in ("objcd_msgs/msg/ObjectChangeArray", "vision_msgs/msg/Detection2DArray"):
        assert t in a.types and t in b.types
    assert _parsed_types.cache_info().hits >= 1
