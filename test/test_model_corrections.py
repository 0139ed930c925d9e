"""Corrections of issue 8, each a test that fails on the earlier model code."""
import dataclasses

import numpy as np
import pytest
import torch

from objcd_ros.geometry import fundamental_from_poses
from objcd_ros.model import ModelConfig, ObjectChange
from objcd_ros.model.attention import ObjectAttention
from objcd_ros.model.change_net import ChangeNet
from objcd_ros.model.gate import gate_loss, gate_targets
from objcd_ros.model.matching import GraphMatcher, ObjectGraph, epipolar_distance, match_confidence, mutual_matches


def test_attention_global_context_changes_alpha_and_gets_gradient():
    torch.manual_seed(0)
    att = ObjectAttention(8)
    O = torch.randn(4, 8, 7, 7)
    alpha, _ = att(O)
    plain = torch.softmax(att.u(O.flatten(2).transpose(1, 2)).squeeze(-1), 1).reshape(4, 7, 7)
    assert (alpha - plain).abs().max() > 1e-3  # u^T o_g no longer cancels in the softmax
    (alpha * torch.randn_like(alpha)).sum().backward()
    g_conv = att.conv.weight.grad.norm()
    g_u = att.u.weight.grad.norm()
    assert g_conv > 1e-2 * g_u, (float(g_conv), float(g_u))  # relative, not "!= 0" (round-off)


def _graph(feats, boxes):
    feats = torch.as_tensor(feats, dtype=torch.float64)
    n = len(feats)
    e = torch.tensor([[i, j] for i in range(n) for j in range(n) if i != j], dtype=torch.long).reshape(-1, 2)
    return ObjectGraph(torch.as_tensor(boxes, dtype=torch.float64), feats, e,
                       torch.ones(len(e), 4, dtype=torch.float64), appearance=feats)


def _gated_pairs(matcher, g1, g2, F=None):
    out = matcher(g1, g2, F)
    if matcher.normalization == "sinkhorn_dustbin":
        return mutual_matches(out.S, 0.5)[0]
    return mutual_matches(out.S, 0.5, match_confidence(out.S, "gate", P=out.P))[0]


@pytest.mark.parametrize("normalization", ["none", "sinkhorn_dustbin"])
@pytest.mark.parametrize("extra", [0, 5])
def test_gate_lone_unrelated_pair_unmatched_identical_matched(normalization, extra):
    rng = np.random.default_rng(extra)
    dim = 16
    a = np.eye(dim)[0]
    b = 0.05 * np.eye(dim)[0] + np.sqrt(1 - 0.05 ** 2) * np.eye(dim)[1]  # cosine 0.05 with a
    distract = rng.normal(size=(extra, dim))
    distract[:, :2] = 0  # unrelated to a and b
    box = [[10.0, 10, 30, 30]]
    boxes = box + [[40.0 + 20 * k, 50, 55 + 20 * k, 65] for k in range(extra)]
    m = GraphMatcher(4, method="gmn", normalization=normalization).double()
    # identical object: matched; unrelated object: unmatched, however many others surround it
    g_a = _graph(np.vstack([a[None], distract]), boxes)
    g_a2 = _graph(np.vstack([a[None], -distract]), boxes)
    g_b = _graph(np.vstack([b[None], -distract]), boxes)
    assert [0, 0] in _gated_pairs(m, g_a, g_a2).tolist()
    assert [0, 0] not in _gated_pairs(m, g_a, g_b).tolist()
    if extra == 0:
        P = m(_graph(a[None], box), _graph(b[None], box)).P
        assert float(P[0, 0].detach()) < 0.5


def test_dustbin_parameters_move_at_adam_scale():
    """The bin score starts at O(1) (not the former 0.5 * tau = 25) and Adam moves it: 60
    steps at lr 0.05 learn a partial assignment (three true pairs, a fourth live object in
    the dustbin). From 25 the same steps leave every object in the dustbin."""
    from objcd_ros.model.losses import dustbin_matching_loss

    m = GraphMatcher(4, method="gmn", normalization="sinkhorn_dustbin").double()
    assert abs(float(m.bin_score.detach())) < 5.0
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    base = rng.normal(size=(3, 16))
    boxes = [[10.0, 10, 30, 30], [50.0, 10, 70, 30], [90.0, 10, 110, 30]]
    g1 = _graph(base, boxes)
    g2 = _graph(np.vstack([base + 0.3 * rng.normal(size=base.shape), rng.normal(size=(1, 16))]),
                boxes + [[130.0, 10, 150, 30]])
    truth = torch.tensor([[0, 0], [1, 1], [2, 2]])
    start = float(m.bin_score.detach())
    opt = torch.optim.Adam(m.parameters(), lr=0.05)
    first = None
    for _ in range(60):
        opt.zero_grad()
        loss = dustbin_matching_loss(m(g1, g2).log_assignment, truth)
        first = float(loss.detach()) if first is None else first
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = m(g1, g2)
        P = out.log_assignment.exp()
        final = float(dustbin_matching_loss(out.log_assignment, truth))
    assert final < 0.5 * first, (first, final)
    assert abs(float(m.bin_score.detach()) - start) > 0.5  # it learns, at Adam's step scale
    assert mutual_matches(out.S, 0.5)[0].tolist() == truth.tolist()
    assert float(P[3, 3]) > 0.9  # the dustbin row takes the new live object
    assert float(P[:3, 4].max()) < 0.05  # and none of the matched keyframe objects


def test_gate_targets_and_loss_train_a_calibrated_gate():
    from objcd_ros.model.gate import MatchGate

    torch.manual_seed(0)
    n = 6
    X = torch.nn.functional.normalize(torch.randn(n, 32), dim=1)
    Y = torch.nn.functional.normalize(X + 0.2 * torch.randn(n, 32), dim=1)
    Y[4:] = torch.nn.functional.normalize(torch.randn(2, 32), dim=1)  # two live objects without a match
    matches = torch.tensor([[i, i] for i in range(4)])
    cos = X @ Y.t()
    pos, neg = gate_targets(n, n, matches, cos, k=2)
    assert pos.sum() == 4 and not (pos & neg).any()
    assert neg[4].all() and neg[:, 5].all()  # every candidate of an unmatched object
    assert neg[0, :4].sum() <= 2  # top-k wrong ones of a matched object (plus unmatched columns)
    gate = MatchGate(w_a=1.0, b=0.0)
    opt = torch.optim.Adam(gate.parameters(), lr=0.1)
    first = None
    for _ in range(200):
        opt.zero_grad()
        loss = gate_loss(gate.logits(cos), pos, neg)
        first = float(loss.detach()) if first is None else first
        loss.backward()
        opt.step()
    p = torch.sigmoid(gate.logits(cos))
    assert float(loss) < 0.5 * first and p[pos].min() > 0.5 and p[neg].max() < 0.5


def test_change_distance_is_scale_free_and_bounded():
    torch.manual_seed(0)
    cn = ChangeNet(8, hidden=4)
    O1, O2 = torch.rand(3, 8, 7, 7), torch.rand(3, 8, 7, 7)
    d = cn(O1, O2).distance
    assert torch.all(d <= 4.0 + 1e-6)
    out = cn(O1 * 20, O2 * 20)
    assert torch.allclose(out.c1.norm(dim=1), torch.ones(3), atol=1e-5)
    # the attention sees the scaled input, the distance is still of unit-length features
    assert torch.all(out.distance <= 4.0 + 1e-6)


def test_object_change_takes_keywords_only_and_matcher_takes_the_config():
    with pytest.raises(TypeError):
        ObjectChange(0, 1, 2, None, None, "a", "b", 1.0, 1.0, 0.5, 0.1)
    cfg = ModelConfig(method="enn", mu=3.0, power_iterations=7)
    m = GraphMatcher(4, cfg)
    assert (m.method, m.mu, m.iterations) == ("enn", 3.0, 7)
    assert GraphMatcher(4, cfg, method="gmn").method == "gmn" and cfg.method == "enn"
    with pytest.raises(ValueError, match="method"):
        GraphMatcher(4, method="bogus")


def test_epipolar_norm_switch():
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.2, 0.0]
    F = torch.as_tensor(fundamental_from_poses(K, K, T))
    b1 = torch.tensor([[100.0, 100, 120, 130]], dtype=torch.float64)
    b2 = torch.tensor([[150.0, 60, 170, 80]], dtype=torch.float64)
    grow = lambda b, s: torch.cat([(b[:, :2] + b[:, 2:]) / 2 - s * (b[:, 2:] - b[:, :2]) / 2,  # noqa: E731
                                   (b[:, :2] + b[:, 2:]) / 2 + s * (b[:, 2:] - b[:, :2]) / 2], 1)
    for norm, fixed, scaled in (("box_i", b2, b1), ("box_j", b1, b2)):
        base = epipolar_distance(F, b1, b2, norm)
        assert float(base) > 0
        if norm == "box_i":
            assert torch.allclose(epipolar_distance(F, b1, grow(b2, 3.0), norm), base)  # box j's size: no effect
            assert torch.allclose(epipolar_distance(F, grow(b1, 2.0), b2, norm), base / 2)
        else:
            assert torch.allclose(epipolar_distance(F, grow(b1, 3.0), b2, norm), base)
            assert torch.allclose(epipolar_distance(F, b1, grow(b2, 2.0), norm), base / 2)
    with pytest.raises(ValueError, match="epipolar_norm"):
        ModelConfig(epipolar_norm="box_k")


def test_training_graphs_get_jitter_and_false_positives():
    from objcd_ros.model import OBJCDNet

    cfg = ModelConfig(classes=["a", "b"], tiny_channels=[8, 16, 16, 32, 32], tiny_fpn_channels=32,
                      change_hidden=8, train_box_jitter=0.1, train_false_positives=3.0)
    model = OBJCDNet(cfg)
    boxes = torch.tensor([[10.0, 10, 40, 50], [60, 20, 90, 40]])
    b, lab = model._graph_boxes(boxes, torch.tensor([0, 1]), (96, 160), np.random.default_rng(0))
    assert len(b) == len(lab) > 2 and torch.equal(lab[:2], torch.tensor([0, 1]))
    assert not torch.equal(b[:2], boxes) and (b[:2] - boxes).abs().max() < 20
    assert torch.all(b[:, 2:] > b[:, :2]) and b[:, 2].max() <= 160 and b[:, 3].max() <= 96
    clean = model._graph_boxes(boxes, torch.tensor([0, 1]), (96, 160), np.random.default_rng(0))
    again = model._graph_boxes(boxes, torch.tensor([0, 1]), (96, 160), np.random.default_rng(0))
    assert torch.equal(clean[0], again[0])  # seeded
    plain = OBJCDNet(dataclasses.replace(cfg, train_box_jitter=0.0, train_false_positives=0.0))
    assert torch.equal(plain._graph_boxes(boxes, torch.tensor([0, 1]), (96, 160), np.random.default_rng(0))[0], boxes)


def test_mobilenet_v2_fpn_uses_strides_8_16_32_and_small_heads():
    from objcd_ros.model import OBJCDNet

    model = OBJCDNet(ModelConfig(backbone="mobilenet_v2_imagenet", min_size=128, max_size=256),
                     load_pretrained=False)
    bb = model.detector.rcnn.backbone
    feats = bb(torch.rand(1, 3, 128, 256))
    assert [tuple(v.shape[-2:]) for v in feats.values()] == [(16, 32), (8, 16), (4, 8), (2, 4)]
    assert bb.out_channels == 96
    assert min(s[0] for s in model.detector.rcnn.rpn.anchor_generator.sizes) == 16
    assert sum(p.numel() for p in model.parameters()) < 5e6  # torchvision's default heads: 19.2 M
    frozen = [p.requires_grad for p in bb.body[0].parameters()]
    assert frozen and not any(frozen)
    assert any(p.requires_grad for p in bb.body[10].parameters())
    from torchvision.ops.misc import FrozenBatchNorm2d

    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in bb.body.modules())
    assert any(isinstance(m, FrozenBatchNorm2d) for m in bb.body.modules())


def test_rotation_homography_prior_disambiguates_a_standing_camera():
    """Zero baseline: F = 0 and appearance ties; only the homography prior places the objects."""
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    yaw = np.deg2rad(5.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
    from objcd_ros.geometry.homography import rotation_homography
    from objcd_ros.model.matching import homography_distance

    H = torch.as_tensor(rotation_homography(K, K, T, max_baseline=0.1))
    assert rotation_homography(K, K, np.block([[T[:3, :3], np.ones((3, 1))], [np.zeros((1, 3)), 1]]), 0.1) is None
    kb = torch.tensor([[60.0, 100, 80, 120], [200, 100, 220, 120]], dtype=torch.float64)
    c = torch.cat([(kb[:, :2] + kb[:, 2:]) / 2, torch.ones(2, 1, dtype=torch.float64)], 1) @ H.t()
    c = c[:, :2] / c[:, 2:]
    lb = torch.cat([c - 10, c + 10], 1)[[1, 0]]  # live 0 is keyframe 1 and vice versa
    Dh = homography_distance(H, kb, lb)
    assert Dh[0, 1] < 1e-6 and Dh[1, 0] < 1e-6 and Dh[0, 0] > 5 and Dh[1, 1] > 5
    feat = torch.ones(2, 4, dtype=torch.float64)
    e = torch.tensor([[0, 1], [1, 0]])
    g1 = ObjectGraph(kb, feat, e, torch.ones(2, 4, dtype=torch.float64))
    g2 = ObjectGraph(lb, feat.clone(), e, torch.ones(2, 4, dtype=torch.float64))
    F0 = torch.zeros(3, 3, dtype=torch.float64)
    on = GraphMatcher(4, method="egmnet_dt", position_prior="homography").double()
    off = GraphMatcher(4, method="egmnet_dt").double()
    assert torch.allclose(off(g1, g2, F0, H).S, torch.ones(2, 2, dtype=torch.float64))  # a tie without it
    out = on(g1, g2, F0, H)
    pairs = mutual_matches(out.S, 0.5, match_confidence(out.S, "gate", P=out.P))[0]
    assert pairs.tolist() == [[0, 1], [1, 0]]
    assert out.P[0, 1] > out.P[0, 0]


def test_segnet_change_masks_use_the_full_resolution_mask():
    from objcd_ros.model import OBJCDNet
    from objcd_ros.model.masks import paste_masks

    torch.manual_seed(0)
    cfg = ModelConfig(classes=["a"], segnet=True, min_size=96, max_size=160, tiny_channels=[8, 16, 16, 32, 32],
                      tiny_fpn_channels=32, change_hidden=8)
    model = OBJCDNet(cfg)
    img = (np.random.default_rng(0).random((96, 160, 3)) * 255).astype(np.uint8)
    boxes = np.array([[10.0, 10, 70, 80]], np.float32)
    kv = model.encode(img, boxes=boxes)
    lv = model.encode(img, boxes=np.zeros((0, 4), np.float32))
    assert kv.mask.shape == (1, 28, 28) and kv.alpha.shape == (1, 7, 7)
    fine = torch.zeros(1, 28, 28)
    fine[0, :, ::4] = 1.0  # thin stripes: lost at 7x7
    kv.mask = fine
    kv.alpha = torch.nn.functional.adaptive_avg_pool2d(fine[:, None], 7)[:, 0]
    r = model.infer(lv, kv, None)  # the keyframe object is unmatched: its mask is pasted
    expect = paste_masks(kv.mask, kv.boxes, (96, 160), cfg.mask_threshold)
    coarse = paste_masks(kv.alpha, kv.boxes, (96, 160), cfg.mask_threshold)
    assert np.array_equal(r.keyframe_mask, expect) and not np.array_equal(expect, coarse)


def test_class_agnostic_nms_drops_cross_class_duplicates():
    """One object, one box: torchvision's per-class NMS keeps a 'car' and a 'bus_stop' box on the
    same object, which the change pipeline would report as an appeared object."""
    from objcd_ros.model.config import ModelConfig
    from objcd_ros.model.detector import ObjectDetector, suppress_across_classes

    det = {"boxes": torch.tensor([[10., 10., 50., 50.], [12., 11., 51., 52.], [100., 10., 140., 50.]]),
           "labels": torch.tensor([0, 1, 1]), "scores": torch.tensor([0.6, 0.9, 0.7])}
    out = suppress_across_classes(det, 0.3)
    assert out["labels"].tolist() == [1, 1] and out["scores"].tolist() == pytest.approx([0.9, 0.7])
    assert torch.equal(out["boxes"][0], det["boxes"][1])
    assert suppress_across_classes(det, 0.0) is det  # off
    assert len(suppress_across_classes(det, 0.99)["boxes"]) == 3  # the pair's IoU is below 0.99
    with pytest.raises(ValueError, match="class_agnostic_nms"):
        ModelConfig(class_agnostic_nms=1.5)
    # wired into the detector's inference output: an untrained detector at score 0 gives many
    # overlapping boxes of different classes; with the option none overlaps by more than 0.3
    from torchvision.ops import box_iou

    cfg = ModelConfig(classes=["a", "b"], score_threshold=0.0, min_size=128, max_size=256,
                      tiny_channels=[8, 16, 24, 32, 48], tiny_fpn_channels=32)
    torch.manual_seed(0)
    d = ObjectDetector(cfg, load_pretrained=False).eval()
    img = torch.rand(3, 128, 256)
    with torch.no_grad():
        off = d([img]).detections[0]
        d.cfg = dataclasses.replace(cfg, class_agnostic_nms=0.3)
        on = d([img]).detections[0]
    iou_off = box_iou(off["boxes"], off["boxes"]).fill_diagonal_(0)
    assert len(off["boxes"]) > 2 and float(iou_off.max()) > 0.3  # the case exists without the option
    iou_on = box_iou(on["boxes"], on["boxes"]).fill_diagonal_(0)
    assert 0 < len(on["boxes"]) < len(off["boxes"]) and float(iou_on.max()) <= 0.3 + 1e-6
