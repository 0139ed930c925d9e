"""The rclpy-free pipeline: keyframe store, association, F, visibility, ChangePipeline."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from objcd_ros.data.camera import camera_pose
from objcd_ros.geometry import fundamental_from_poses, relative_pose
from objcd_ros.geometry.synthetic import intrinsics, render, street_scene
from objcd_ros.model.status import ChangeStatus
from objcd_ros.pipeline import (ChangePipeline, ExternalDetections, FSource, Frame, Keyframe, KeyframeStore,
                                PipelineConfig, SkipReason, ray_visible)

W, H = 320, 180
K = intrinsics(W, H, 70.0)
BOXES = np.array([[20, 40, 80, 150], [110, 30, 160, 120], [200, 60, 260, 170], [270, 20, 310, 90]], np.float32)
NAMES = ["sign", "pole", "bin", "sign"]


def _frame(stamp: int, image: np.ndarray, pose=None, boxes=None, names=None, k=K) -> Frame:
    dets = None
    if boxes is not None:
        dets = ExternalDetections(boxes, names, np.linspace(0.9, 0.6, len(boxes)))
    return Frame(stamp, "cam", image, k, pose, dets)


@pytest.fixture(scope="module")
def images():
    scene = street_scene(np.random.default_rng(3))
    T0 = np.eye(4)
    # synthetic.render takes camera-from-scene transforms; the scene frame is camera 0
    img0 = render(scene, K, T0, (W, H))
    return scene, img0


@pytest.fixture(scope="module")
def model():
    import torch

    from objcd_ros.model import ModelConfig, OBJCDNet

    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = ModelConfig.from_file("config/model_default.yaml")
    cfg.classes = ["bin", "pole", "sign"]
    cfg.method = "nn"
    return OBJCDNet(cfg, load_pretrained=False).eval()


def _pipeline(model, **kw) -> ChangePipeline:
    p = ChangePipeline(model, PipelineConfig(detection_source="external", **kw))
    p.set_thresholds(gamma=0.0)  # mutual argmax alone decides (see test docstrings)
    return p


# ------------------------------------------------------------------ keyframe store
def _kf(kid: str, pose) -> Keyframe:
    return Keyframe(kid, Frame(0, "map", np.zeros((4, 4, 3), np.uint8), K, pose))


def test_store_associates_nearest_in_position_and_direction_within_thresholds():
    s = KeyframeStore(capacity=10, max_distance_m=5.0, max_angle_deg=30.0)
    s.add(_kf("a", camera_pose(0, 0, 1.5)))
    s.add(_kf("b", camera_pose(4, 0, 1.5)))
    s.add(_kf("c", camera_pose(6, 0, 1.5, yaw=np.radians(90))))  # nearest to x=6 but looks sideways
    s.add(_kf("nopose", None))
    kf, how = s.associate(Frame(1, "cam", np.zeros((4, 4, 3), np.uint8), K, camera_pose(5.5, 0.2, 1.5)))
    assert (kf.keyframe_id, how) == ("b", "pose")
    kf, how = s.associate(Frame(1, "cam", np.zeros((4, 4, 3), np.uint8), K, camera_pose(30, 0, 1.5)))
    assert kf is None and "nearest" in how
    # no pose on the live frame: the most recently added keyframe
    kf, how = s.associate(Frame(1, "cam", np.zeros((4, 4, 3), np.uint8), K, None))
    assert (kf.keyframe_id, how) == ("nopose", "latest")


def test_store_is_bounded_and_replaces_by_id():
    s = KeyframeStore(capacity=2)
    for k in ("a", "b", "a", "c"):
        s.add(_kf(k, None))
    assert [k.keyframe_id for k in s.keyframes()] == ["a", "c"] and s.evicted == 1
    assert s.associate(Frame(1, "cam", np.zeros((4, 4, 3), np.uint8)))[0].keyframe_id == "c"


# ------------------------------------------------------------------ visibility
def test_ray_visibility():
    T = camera_pose(0, 0, 1.5)
    box = np.array([150, 80, 170, 100.0])  # near the image centre
    assert ray_visible(box, K, T, K, T, (H, W), 1.0, 80.0)
    behind = camera_pose(0, 0, 1.5, yaw=np.radians(180))
    assert not ray_visible(box, K, T, K, behind, (H, W), 1.0, 80.0)
    # a camera 10 m ahead looking back sees the ray's near part ...
    ahead_back = camera_pose(10, 0, 1.5, yaw=np.radians(180))
    assert ray_visible(box, K, T, K, ahead_back, (H, W), 1.0, 80.0)
    # ... but not when the object must lie beyond it (near limit 20 m)
    assert not ray_visible(box, K, T, K, ahead_back, (H, W), 20.0, 80.0)
    # a sideways camera at the same place cannot see a forward ray
    side = camera_pose(0, 0, 1.5, yaw=np.radians(90))
    assert not ray_visible(box, K, T, K, side, (H, W), 1.0, 80.0)

    # an object at the image's right edge, live camera turned 4 degrees left: its centre ray
    # leaves the live image but its left corners stay inside, so it is visible (DISAPPEARED)
    edge = np.array([290, 80, 318, 100.0])
    left = camera_pose(0, 0, 1.5, yaw=np.radians(4))
    centre = np.array([304, 90, 304, 90.0])  # a box that is only the centre point
    assert not ray_visible(centre, K, T, K, left, (H, W), 1.0, 80.0)
    assert ray_visible(edge, K, T, K, left, (H, W), 1.0, 80.0)
    assert not ray_visible(edge, K, T, K, camera_pose(0, 0, 1.5, yaw=np.radians(12)), (H, W), 1.0, 80.0)


# ------------------------------------------------------------------ pipeline
def test_identical_views_with_given_boxes_are_unchanged(model, images):
    """Same image and boxes on both sides: node features are identical, so with the nn
    method each object's best partner both ways is itself (cosine 1 on the diagonal)
    and its change distance is 0 -> UNCHANGED, whatever the (untrained) weights."""
    _, img = images
    p = _pipeline(model)
    kf = p.add_keyframe(_frame(1, img, boxes=BOXES, names=NAMES))
    assert isinstance(kf, Keyframe) and len(kf.object_ids) == 4
    out = p.process(_frame(2, img, boxes=BOXES, names=NAMES))
    assert out.ok, out
    assert [c.status for c in out.change.changes] == [ChangeStatus.UNCHANGED] * 4
    assert [(c.live_index, c.keyframe_index) for c in out.change.changes] == [(i, i) for i in range(4)]
    assert [c.live_class for c in out.change.changes] == NAMES  # the external detector's names
    assert out.change.live.name(2) == "bin" and out.keyframe.keyframe_id == kf.keyframe_id
    # no poses; identical images have no baseline, which the estimator detects
    assert out.f_source == FSource.NONE and "degenerate" in out.f_reason, out.f_reason
    assert out.change.live_mask.shape == (H, W) and not out.change.live_mask.any()
    assert {"associate", "encode", "match", "total"} <= set(out.timings_ms)


def test_unknown_external_classes_keep_their_names_and_are_counted(model, images):
    """Classes the model lacks ("zebra", "car") are encoded with label 0 but published
    with the detector's own names, and counted."""
    from objcd_ros.ros import convert as cv

    _, img = images
    names = ["zebra", "pole", "bin", "car"]
    p = _pipeline(model)
    p.add_keyframe(_frame(1, img, boxes=BOXES, names=names))
    assert p.unknown_class_detections == 2
    out = p.process(_frame(2, img, boxes=BOXES, names=names))
    assert out.ok and p.unknown_class_detections == 4
    msgs = cv.result_msgs(out, img, img)
    for topic in ("detections", "keyframe_detections"):
        assert [d.results[0].hypothesis.class_id for d in msgs[topic].detections] == names
    assert [c.live.results[0].hypothesis.class_id for c in msgs["changes"].changes] == names
    assert [c.keyframe.results[0].hypothesis.class_id for c in msgs["changes"].changes] == names


def test_removed_and_added_objects(model, images):
    """Live boxes: 0, 1, 3 of the keyframe plus a new one -> keyframe box 2 DISAPPEARED
    (poses say the live camera could see it), the new box APPEARED."""
    _, img = images
    T = camera_pose(0, 0, 1.5)
    p = _pipeline(model)
    p.add_keyframe(_frame(1, img, T, BOXES, NAMES))
    live_boxes = np.vstack([BOXES[[0, 1, 3]], [[170, 130, 195, 175]]])
    out = p.process(_frame(2, img, T, live_boxes, ["sign", "pole", "sign", "bollard"]))
    assert out.ok and out.f_source == FSource.NONE and "baseline" in out.f_reason  # same camera centre
    st = {(c.live_index, c.keyframe_index): c.status for c in out.change.changes}
    assert st == {(0, 0): ChangeStatus.UNCHANGED, (1, 1): ChangeStatus.UNCHANGED, (2, 3): ChangeStatus.UNCHANGED,
                  (3, -1): ChangeStatus.APPEARED, (-1, 2): ChangeStatus.DISAPPEARED}
    assert out.change.keyframe_mask.any()  # the disappeared object is in the keyframe change mask


def test_keyframe_objects_behind_the_live_camera_are_out_of_view(model, images):
    _, img = images
    T = camera_pose(0, 0, 1.5)
    back = camera_pose(0.5, 0, 1.5, yaw=np.radians(180))
    p = _pipeline(model, assoc_max_angle_deg=180.0)
    p.add_keyframe(_frame(1, img, T, BOXES, NAMES))
    out = p.process(_frame(2, img, back, BOXES[:0], []))
    assert out.ok and out.f_source == FSource.POSES
    assert [c.status for c in out.change.changes] == [ChangeStatus.OUT_OF_VIEW] * 4
    assert not out.change.keyframe_mask.any()  # not a change, so not in the change mask
    # the default association thresholds do not pair a camera looking the other way
    p2 = _pipeline(model)
    p2.add_keyframe(_frame(1, img, T, BOXES, NAMES))
    skip = p2.process(_frame(2, img, back, BOXES[:0], []))
    assert not skip.ok and skip.reason == SkipReason.NO_KEYFRAME_NEAR


def test_fundamental_sources(model, images):
    scene, img0 = images
    from objcd_ros.geometry.synthetic import pose

    T01 = pose(yaw_deg=6, t=(0.6, 0, 0.4))
    img1 = render(scene, K, T01, (W, H))
    T_map_kf = np.eye(4)
    T_map_live = np.linalg.inv(T01)
    p = _pipeline(model)
    p.add_keyframe(_frame(1, img0, T_map_kf, BOXES, NAMES))
    out = p.process(_frame(2, img1, T_map_live, BOXES, NAMES))
    assert out.f_source == FSource.POSES and out.inliers == 0
    F = fundamental_from_poses(K, K, relative_pose(T_map_kf, T_map_live))
    assert np.allclose(out.F, F)
    est = p.process(_frame(3, img1, None, BOXES, NAMES))
    assert est.f_source == FSource.ESTIMATED and est.inliers >= 15
    x0 = np.array([100.0, 90.0, 1.0])
    line = est.F @ x0  # same epipolar geometry up to scale and sign
    line_true = F @ x0
    assert abs(abs(np.dot(line[:2], line_true[:2]) / np.linalg.norm(line[:2]) / np.linalg.norm(line_true[:2])) - 1) < 1e-2
    blank = p.process(_frame(4, np.full((H, W, 3), 90, np.uint8), None, BOXES, NAMES))
    assert blank.ok and blank.f_source == FSource.NONE and blank.F is None and "estimation failed" in blank.f_reason


def test_skips_and_runtime_thresholds(model, images):
    _, img = images
    p = _pipeline(model)
    s = p.process(_frame(1, img, None, BOXES, NAMES))
    assert not s.ok and s.reason == SkipReason.NO_KEYFRAME
    kf = p.add_keyframe(_frame(1, img, None, BOXES, NAMES))
    s = p.process(_frame(2, img))  # no external detections
    assert s.reason == SkipReason.MISSING_DETECTIONS and "external" in s.detail
    bad = p.add_keyframe(_frame(3, img))
    assert not bad.ok and bad.reason == SkipReason.MISSING_DETECTIONS
    before = kf.encoded
    own, cfg_before = model.settings(), model.cfg.to_dict()
    p.set_thresholds(max_objects=2, change_threshold=0.2)
    assert (p.settings.max_objects, p.settings.change_threshold) == (2, 0.2)
    out = p.process(_frame(4, img, None, BOXES, NAMES))
    assert kf.encoded is not before and len(out.change.keyframe) == 2 and len(out.change.live) == 2
    p.set_thresholds(max_objects=50, change_threshold=-1.0, gamma=0.7, score_threshold=0.9)
    assert p.settings.change_threshold == own.change_threshold  # -1: the model file's own, resolved here
    assert (p.settings.gamma, p.settings.score_threshold) == (0.7, 0.9)
    p.set_thresholds(gamma=-1.0, score_threshold=-1.0, method="")  # back to the model's own
    assert p.settings == own
    # the model is only read: its config and its detector's limits are as the file says
    assert model.cfg.to_dict() == cfg_before and model.settings() == own
    rh = model.detector.rcnn.roi_heads
    assert (rh.score_thresh, rh.detections_per_img) == (own.score_threshold, own.max_objects)
    from objcd_ros.pipeline import params

    q = _pipeline(model)
    q.set_thresholds(**params.threshold_kwargs(params.defaults()))  # what the node and replay do at configure
    assert q.settings == own
    with pytest.raises(ValueError):
        p.set_thresholds(near_m=90.0)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area = lambda c: np.prod(c[:, 2:] - c[:, :2], axis=1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


@pytest.fixture(scope="module")
def shipped():
    import torch

    from objcd_ros.model import load_default

    torch.set_num_threads(1)
    return load_default()


def test_model_detector_source_with_the_shipped_model(shipped):
    """The pipeline's own-detector path with the shipped model on held-out benchmark pairs
    (town 2, never trained on), floors measured 2026-12-18 with margin: identical views
    give every detection UNCHANGED; on real pairs with poses the detections find the
    ground-truth objects (pooled recall 0.40, precision 0.91 measured), detected unchanged
    objects are mostly UNCHANGED (0.55) and detected changed ones are flagged (9 of 9)."""
    from objcd_ros.data import SynthConfig, generate_pair
    from objcd_ros.pipeline.debug import render_debug

    s = generate_pair(seed=2, location=100001, set_id=2, cfg=SynthConfig(town=2))
    p = ChangePipeline(shipped, PipelineConfig())
    p.add_keyframe(Frame(1, "map", s.image0, s.K0, np.eye(4)))
    same = p.process(Frame(2, "cam", s.image0, s.K0, np.eye(4)))
    assert same.ok and len(same.change.live) >= 5
    assert [c.status for c in same.change.changes] == [ChangeStatus.UNCHANGED] * len(same.change.live)
    rgb = render_debug(same.change, s.image0, s.image0, "NONE")
    assert rgb.shape[1] == 2 * s.image0.shape[1] and rgb.shape[0] > s.image0.shape[0] and rgb.dtype == np.uint8

    found = hits = n_gt = n_det = 0
    unchanged, changed = [], []
    for location, set_id in ((100001, 2), (100001, 4), (100003, 2), (100003, 3)):
        s = generate_pair(seed=2, location=location, set_id=set_id, cfg=SynthConfig(town=2))
        p = ChangePipeline(shipped, PipelineConfig())
        p.add_keyframe(Frame(1, "map", s.image0, s.K0, np.eye(4)))
        out = p.process(Frame(2, "cam", s.image1, s.K1, np.linalg.inv(s.T_0to1)))  # T_map_cam of the live view
        assert out.ok and out.f_source == FSource.POSES
        det = out.change.live.boxes
        n_gt, n_det = n_gt + len(s.boxes1), n_det + len(det)
        if not len(det):
            continue
        iou = _iou(s.boxes1, det)
        found, hits = found + int((iou.max(1) >= 0.5).sum()), hits + int((iou.max(0) >= 0.5).sum())
        status = {c.live_index: c.status for c in out.change.changes if c.live_index >= 0}
        for g in np.flatnonzero(iou.max(1) >= 0.5):
            (changed if s.changed1[g] else unchanged).append(status[int(iou[g].argmax())])
    assert found / n_gt >= 0.3 and hits / max(n_det, 1) >= 0.7, (found, n_gt, hits, n_det)
    assert np.mean([st == ChangeStatus.UNCHANGED for st in unchanged]) >= 0.4, unchanged
    assert len(changed) >= 5 and np.mean([st != ChangeStatus.UNCHANGED for st in changed]) >= 0.7, changed


def test_pipeline_imports_no_rclpy():
    import subprocess

    code = ("import sys, objcd_ros.pipeline as p, objcd_ros.pipeline.core, objcd_ros.pipeline.debug; "
            "bad = [m for m in sys.modules if m.startswith('rclpy')]; print(bad); sys.exit(bool(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_parameter_file_and_validation(tmp_path):
    from objcd_ros.pipeline import params

    values = params.load_yaml("config/change_node.yaml")
    assert values == params.defaults()  # the shipped file states every default
    assert set(values) == set(params.PARAMS)
    cfg = params.pipeline_config(values)
    assert cfg.far_m == 80.0 and cfg.estimation.scale == 0.5
    assert params.threshold_kwargs({"epipolar_mu": 0.0, "gamma": 0.3}) == {"mu": "std", "gamma": 0.3}
    assert params.validate("gamma", 1.5) == "gamma must be in [0.0, 1.0] or -1 (the model's own), got 1.5"
    assert params.validate("gamma", -1.0) is None and params.validate("gamma", -0.5) is not None
    assert params.validate("epipolar_mu", -1.0) is not None  # only the thresholds have a model's own
    assert "must be one of" in params.validate("method", "hungarian")
    assert params.validate("method", "egmnet-fc") is None
    assert "must be a int" in params.validate("max_objects", 2.5)
    assert params.validate("gamma", float("nan")) is not None
    bad = tmp_path / "bad.yaml"
    bad.write_text("change_node:\n  ros__parameters:\n    visibility_near_m: 90.0\n")
    with pytest.raises(ValueError, match="visibility_near_m .* must be below"):
        params.load_yaml(bad)
    bad.write_text("change_node:\n  ros__parameters:\n    qamma: 0.4\n")
    with pytest.raises(ValueError, match="unknown parameter 'qamma'"):
        params.load_yaml(bad)
    bad.write_text("change_node:\n  ros__parameters: [gamma: 0.4\n")  # unclosed flow sequence
    with pytest.raises(ValueError, match=r"bad\.yaml: not valid YAML at line \d+"):
        params.load_yaml(bad)
    bad.write_text("change_node: {ros__parameters: 5}\n")
    with pytest.raises(ValueError, match=r"bad\.yaml: change_node\.ros__parameters must be a mapping"):
        params.load_yaml(bad)


def test_two_pipelines_on_one_model_keep_their_own_thresholds(model, images):
    """One model, two pipelines with other thresholds, calls interleaved: each gets its own
    decisions, and the model's own settings stay the model file's."""
    from objcd_ros.model.status import ChangeStatus

    _, img = images
    own = model.settings()
    a, b = _pipeline(model), _pipeline(model)
    a.set_thresholds(gamma=0.0, max_objects=2)  # mutual argmax alone decides, two objects
    b.set_thresholds(gamma=1.0)  # no confidence exceeds 1: nothing is matched
    for p in (a, b):
        assert p.add_keyframe(_frame(1, img, None, BOXES, NAMES)).ok

    def run(p):
        out = p.process(_frame(2, img, None, BOXES, NAMES))
        assert out.ok
        return sorted(c.status for c in out.change.changes), len(out.change.live)

    first_a, first_b = run(a), run(b)
    assert first_a[1] == 2 and first_b[1] == len(BOXES)
    assert ChangeStatus.APPEARED not in first_a[0]  # the same image: both objects matched
    assert set(first_b[0]) == {ChangeStatus.APPEARED, ChangeStatus.DISAPPEARED}
    assert (run(a), run(b)) == (first_a, first_b)  # unaffected by the other's calls
    # the detector path: score threshold and max objects per pipeline too
    lo, hi = ChangePipeline(model), ChangePipeline(model)
    lo.set_thresholds(score_threshold=0.0, max_objects=3)
    hi.set_thresholds(score_threshold=1.0)
    for p in (lo, hi):
        p.add_keyframe(_frame(1, img))
    n_lo, n_hi = (len(p.process(_frame(2, img)).change.live) for p in (lo, hi))
    assert n_lo == 3 and n_hi == 0 and len(lo.process(_frame(3, img)).change.live) == 3
    assert model.settings() == own and ChangePipeline(model).settings == own


def test_load_model_falls_back_to_a_seeded_untrained_model_loudly(tmp_path):
    """No model in the models folder (an empty one): a seeded, untrained model, said loudly;
    two loads are the same network, and the model is as its config says (a method parameter goes
    to the pipeline's settings, never into the model)."""
    from objcd_ros.pipeline import load_model

    said = []
    a = load_model("", warn=said.append, models_dir=str(tmp_path))
    b = load_model("", warn=said.append, models_dir=str(tmp_path))
    assert not a.trained and not b.trained
    assert "UNTRAINED" in said[0] and "seed" in a.source and "UNTRAINED" in a.source
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys() and all(np.array_equal(sa[k].numpy(), sb[k].numpy()) for k in sa)
    assert a.model.cfg.method == b.model.cfg.method == "egmnet_dt"


def test_load_model_says_the_shipped_model_is_trained_on_synthetic_streets():
    """Domain honesty (issue 16): the node / replay start-up says where the shipped model comes from."""
    from objcd_ros.model import default_weights_path
    from objcd_ros.pipeline import load_model

    if not default_weights_path().is_file():
        pytest.skip("no shipped model in this tree")
    said = []
    lm = load_model("", warn=said.append)
    assert lm.trained and "synthetic" in lm.source
    assert any("synthetic street scenes" in m and "detection_source: external" in m and "objcd train" in m
               for m in said), said


def test_vectorized_visibility_agrees_with_a_dense_ray_sample():
    """rays_visible against brute force: sample 2000 points along each box's centre and corner
    rays and project them."""
    from objcd_ros.pipeline import rays_visible

    rng = np.random.default_rng(1)
    T_kf = camera_pose(0, 0, 1.5)
    boxes = np.c_[rng.uniform(0, W - 20, (60, 2)) * [1, H / W], np.zeros((60, 2))]
    boxes[:, 2:] = boxes[:, :2] + 10
    extra, visible_total = 0, 0
    for yaw in (0, 40, 75, 100, 180, 260):
        T_live = camera_pose(rng.uniform(-3, 6), rng.uniform(-2, 2), 1.5, yaw=np.radians(yaw))
        got = rays_visible(boxes, K, T_kf, K, T_live, (H, W), 1.0, 80.0)
        T = np.linalg.inv(T_live) @ T_kf
        for b, g in zip(boxes, got):
            inside = False
            for u, v in (((b[0] + b[2]) / 2, (b[1] + b[3]) / 2), (b[0], b[1]), (b[2], b[1]), (b[0], b[3]),
                         (b[2], b[3])):
                ray = np.linalg.solve(K, [u, v, 1.0])
                X = np.linspace(1.0, 80.0, 2000)[:, None] * ray
                Xl = X @ T[:3, :3].T + T[:3, 3]
                front = Xl[:, 2] > 0.01
                uv = (Xl[front] @ K.T)
                uv = uv[:, :2] / uv[:, 2:]
                inside |= bool(np.any((uv[:, 0] >= 0) & (uv[:, 0] <= W) & (uv[:, 1] >= 0) & (uv[:, 1] <= H)))
            if inside:
                assert g, (yaw, b)
            extra += int(g and not inside)  # the exact test may find a crossing between samples
            visible_total += int(inside)
    assert extra <= 2 and 0 < visible_total < 6 * 60  # both outcomes occur


def test_rotation_homography_from_poses_maps_keyframe_pixels_when_the_camera_only_rotates():
    """The position prior's H: a pure rotation maps keyframe pixels onto the live pixels of the
    same ray; a baseline beyond the limit, or a missing pose, gives no H."""
    from objcd_ros.pipeline.fundamental import rotation_homography_from_poses

    K = np.array([[300.0, 0, 160], [0, 300.0, 90], [0, 0, 1]])
    c, s_ = np.cos(0.2), np.sin(0.2)
    T_world_live = np.eye(4)
    T_world_live[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]  # yawed, same centre
    key = Frame(stamp_ns=1, frame_id="k", image=np.zeros((180, 320, 3), np.uint8), K=K, pose=np.eye(4))
    live = Frame(stamp_ns=2, frame_id="l", image=np.zeros((180, 320, 3), np.uint8), K=K, pose=T_world_live)
    H = rotation_homography_from_poses(key, live, 0.5)
    X = np.array([0.3, -0.1, 5.0])  # a point in the world (= keyframe camera) frame
    x_key = K @ X
    x_live = K @ (np.linalg.inv(T_world_live) @ np.r_[X, 1.0])[:3]
    p = H @ x_key
    assert np.allclose(p[:2] / p[2], x_live[:2] / x_live[2], atol=1e-6)
    moved = T_world_live.copy()
    moved[:3, 3] = [2.0, 0, 0]
    assert rotation_homography_from_poses(key, Frame(stamp_ns=3, frame_id="l", image=live.image, K=K, pose=moved), 0.5) is None
    assert rotation_homography_from_poses(key, Frame(stamp_ns=4, frame_id="l", image=live.image, K=K, pose=None), 0.5) is None
