"""Geometry core: F from poses, F estimation, normalized epipolar distance."""
from __future__ import annotations

import numpy as np
import pytest

from objcd_ros.geometry import (
    Features,
    epipolar_weight,
    estimate_fundamental,
    extract_features,
    fundamental_from_poses,
    normalized_epipolar_distance,
    relative_pose,
    symmetric_epipolar_distance,
)
from objcd_ros.geometry.synthetic import (
    intrinsics,
    pose,
    project,
    render,
    sample_plane_points,
    street_scene,
)

W, H = 640, 480


def _random_points(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-3, 2, n), rng.uniform(4, 30, n)])


def test_fundamental_from_poses_zero_residual():
    rng = np.random.default_rng(0)
    K0, K1 = intrinsics(W, H, 70), intrinsics(800, 600, 60)
    T = pose(yaw_deg=17, pitch_deg=-3, roll_deg=2, t=(0.7, -0.2, 0.4))
    F = fundamental_from_poses(K0, K1, T)
    X = _random_points(rng, 200)
    x0, _ = project(K0, np.eye(4), X)
    x1, z1 = project(K1, T, X)
    assert np.all(z1 > 0)
    assert np.isclose(np.linalg.norm(F), 1.0)
    assert np.linalg.matrix_rank(F, tol=1e-9) == 2
    assert np.max(symmetric_epipolar_distance(F, x0, x1)) < 1e-8
    # the convention matters: the transposed F does not fit
    assert np.median(symmetric_epipolar_distance(F.T, x0, x1)) > 1.0


def test_relative_pose_matches_direct_transform():
    Tw0 = pose(yaw_deg=30, t=(1, 0, 2))
    Tw1 = pose(yaw_deg=-10, pitch_deg=4, t=(0, 0.5, -1))
    T01 = relative_pose(Tw0, Tw1)
    X0 = np.array([1.0, 2.0, 3.0, 1.0])
    np.testing.assert_allclose(Tw1 @ (T01 @ X0), Tw0 @ X0, atol=1e-12)


def test_fundamental_from_poses_rejects_bad_input_and_zero_baseline():
    K = intrinsics(W, H)
    with pytest.raises(ValueError, match="rotation"):
        bad = np.eye(4)
        bad[0, 0] = 2
        fundamental_from_poses(K, K, bad)
    with pytest.raises(ValueError, match="shape"):
        fundamental_from_poses(K[:2], K, np.eye(4))
    assert not np.any(fundamental_from_poses(K, K, pose(yaw_deg=5)))  # pure rotation


def _two_views(seed: int, T: np.ndarray, planar: bool = False):
    rng = np.random.default_rng(seed)
    scene = street_scene(rng, planar=planar)
    K = intrinsics(W, H)
    img0 = render(scene, K, np.eye(4), (W, H))
    img1 = render(scene, K, T, (W, H))
    noise = np.random.default_rng(seed + 1)
    img1 = np.clip(img1 + noise.normal(0, 3, img1.shape), 0, 255).astype(np.uint8)
    return scene, K, img0, img1


@pytest.mark.parametrize("feature,estimator", [("rootsift", "poselib"), ("orb", "poselib"),
                                               ("rootsift", "magsac")])
def test_estimated_F_fits_true_correspondences(feature, estimator):
    T = pose(yaw_deg=12, pitch_deg=2, roll_deg=-1, t=(0.8, 0.1, 0.5))
    scene, K, img0, img1 = _two_views(3, T)
    res = estimate_fundamental(img0, img1, feature=feature, estimator=estimator)
    assert res.ok, res.reason
    assert res.num_inliers >= 50 and 0 < res.inlier_ratio <= 1
    X = sample_plane_points(scene, np.random.default_rng(5), 2000)
    x0, z0 = project(K, np.eye(4), X)
    x1, z1 = project(K, T, X)
    keep = (z0 > 0) & (z1 > 0) & np.all((x0 >= 0) & (x0 < [W, H]) & (x1 >= 0) & (x1 < [W, H]), 1)
    err = symmetric_epipolar_distance(res.F, x0[keep], x1[keep])
    assert np.median(err) < 1.0, np.median(err)


def test_estimator_with_half_pixel_noise_and_outliers():
    """Precomputed features of exact projections + 0.5 px noise + 30% outliers."""
    rng = np.random.default_rng(11)
    K = intrinsics(W, H)
    T = pose(yaw_deg=-20, t=(-0.6, 0.2, 0.3))
    X = _random_points(rng, 600)
    x0, _ = project(K, np.eye(4), X)
    x1, _ = project(K, T, X)
    keep = np.all((x0 >= 0) & (x0 < [W, H]) & (x1 >= 0) & (x1 < [W, H]), 1)
    x0, x1 = x0[keep], x1[keep]
    n = len(x0)
    noisy0 = x0 + rng.normal(0, 0.5, x0.shape)
    noisy1 = x1 + rng.normal(0, 0.5, x1.shape)
    out = rng.random(n) < 0.3
    noisy1[out] = rng.uniform([0, 0], [W, H], (out.sum(), 2))
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    f0 = Features("rootsift", noisy0.astype(np.float32), desc, (W, H))
    f1 = Features("rootsift", noisy1.astype(np.float32), desc.copy(), (W, H))
    res = estimate_fundamental(None, None, features0=f0, features1=f1)
    assert res.ok, res.reason
    err = symmetric_epipolar_distance(res.F, x0[~out], x1[~out])
    assert np.median(err) < 1.0, np.median(err)
    assert res.num_inliers >= 0.8 * (~out).sum()


def test_precomputed_keyframe_features_give_the_same_result():
    T = pose(yaw_deg=8, t=(0.5, 0.0, 0.2))
    _, _, img0, img1 = _two_views(7, T)
    full = estimate_fundamental(img0, img1)
    f0 = extract_features(img0)
    reused = estimate_fundamental(None, img1, features0=f0)
    assert full.ok and reused.ok
    np.testing.assert_allclose(np.abs(full.F), np.abs(reused.F), atol=1e-9)
    assert reused.features0 is f0


@pytest.mark.parametrize("case", ["tiny", "blank", "planar", "identical", "none", "channels",
                                  "mismatched_kinds"])
def test_failure_results(case):
    T = pose(yaw_deg=10, t=(0.5, 0, 0.3))
    _, _, img0, img1 = _two_views(2, T, planar=(case == "planar"))
    kw = {}
    if case == "tiny":
        img0 = img0[:5, :5]
    elif case == "blank":
        img1 = np.zeros((H, W), np.uint8)
    elif case == "identical":
        img1 = img0.copy()
    elif case == "none":
        img0 = None
    elif case == "channels":
        img0 = np.zeros((H, W, 2), np.uint8)
    elif case == "mismatched_kinds":
        kw = {"features0": extract_features(img0, kind="orb")}
        img0 = None
    if case == "mismatched_kinds":
        with pytest.raises(ValueError, match="cannot match"):
            estimate_fundamental(img0, img1, **kw)
        return
    res = estimate_fundamental(img0, img1, **kw)
    assert not res.ok and res.F is None
    expected = {"tiny": "too few features", "blank": "too few features", "planar": "degenerate",
                "identical": "degenerate", "none": "bad input", "channels": "bad input"}[case]
    assert expected in res.reason, res.reason


def _median_true_error(F, scene, K, T, seed=2):
    X = sample_plane_points(scene, np.random.default_rng(seed), 2000)
    x0, z0 = project(K, np.eye(4), X)
    x1, z1 = project(K, T, X)
    keep = (z0 > 0) & (z1 > 0) & np.all((x0 >= 0) & (x0 < [W, H]) & (x1 >= 0) & (x1 < [W, H]), 1)
    return float(np.median(symmetric_epipolar_distance(F, x0[keep], x1[keep])))


def test_grey_uint16_and_float_images_give_a_correct_F():
    """Not just ok: the F from a uint16 grey and a float [0, 1] colour image fits the true
    correspondences, and the conversion keeps the grey levels (min-max scaled, not
    wrapped or truncated to 0)."""
    from objcd_ros.geometry.features import to_gray

    T = pose(yaw_deg=10, t=(0.6, 0, 0.3))
    scene, K, img0, img1 = _two_views(4, T)
    grey0 = img0.mean(axis=2)
    g0 = (grey0 * 257).astype(np.uint16)
    g1 = img1.astype(np.float32) / 255.0
    for a, b in ((g0, g1), (g0, img1), (img0, g1)):
        res = estimate_fundamental(a, b)
        assert res.ok, res.reason
        assert res.num_inliers >= 50, res.num_inliers
        assert _median_true_error(res.F, scene, K, T) < 1.0
    span = grey0.max() - grey0.min()
    expected = (grey0 - grey0.min()) * 255.0 / span
    assert np.abs(to_gray(g0).astype(float) - expected).max() <= 1.0
    lo, hi = float(img1.min()), float(img1.max())  # float colour: one min-max over all channels
    expected1 = (to_gray(img1).astype(float) - lo) * 255.0 / (hi - lo)
    assert np.abs(to_gray(g1).astype(float) - expected1).max() <= 2.0


def _loop_D(F, b0, b1):
    D = np.zeros((len(b0), len(b1)))
    for i, bi in enumerate(b0):
        p = np.array([(bi[0] + bi[2]) / 2, (bi[1] + bi[3]) / 2, 1.0])
        for j, bj in enumerate(b1):
            q = np.array([(bj[0] + bj[2]) / 2, (bj[1] + bj[3]) / 2, 1.0])
            line = F.T @ q
            dist = (p @ line) / np.linalg.norm(line[:2])
            v = dist * line[:2] / np.linalg.norm(line[:2])
            wj, hj = bj[2] - bj[0], bj[3] - bj[1]
            D[i, j] = np.sqrt(v[0] ** 2 / wj**2 + v[1] ** 2 / hj**2)
    return D


def _random_boxes(rng, n):
    xy = rng.uniform([0, 0], [600, 440], (n, 2))
    return np.hstack([xy, xy + rng.uniform(5, 120, (n, 2))])


def test_normalized_epipolar_distance_equals_loop_and_torch():
    rng = np.random.default_rng(1)
    K = intrinsics(W, H)
    F = fundamental_from_poses(K, K, pose(yaw_deg=15, t=(0.7, 0.1, 0.3)))
    b0, b1 = _random_boxes(rng, 9), _random_boxes(rng, 13)
    D = normalized_epipolar_distance(F, b0, b1)
    assert D.shape == (9, 13)
    np.testing.assert_allclose(D, _loop_D(F, b0, b1), rtol=1e-10)
    torch = pytest.importorskip("torch")
    Dt = normalized_epipolar_distance(torch.as_tensor(F), torch.as_tensor(b0), torch.as_tensor(b1))
    np.testing.assert_allclose(Dt.numpy(), D, rtol=1e-10)
    Wn, Wt = epipolar_weight(D, "std"), epipolar_weight(Dt, "std")
    np.testing.assert_allclose(Wt.numpy(), Wn, rtol=1e-10)


def test_normalized_distance_is_zero_for_true_matches_and_weights():
    K = intrinsics(W, H)
    T = pose(yaw_deg=10, t=(0.8, 0, 0.2))
    F = fundamental_from_poses(K, K, T)
    X = np.array([[-2, 0, 10], [1, 0.5, 15], [3, -1, 8]], float)
    x0, _ = project(K, np.eye(4), X)
    x1, _ = project(K, T, X)
    b0 = np.hstack([x0 - 10, x0 + 10])
    b1 = np.hstack([x1 - 12, x1 + 12])
    D = normalized_epipolar_distance(F, b0, b1)
    assert np.allclose(np.diag(D), 0, atol=1e-9)
    Wt = epipolar_weight(D, 2.0)
    assert np.allclose(np.diag(Wt), 1.0) and np.all(Wt <= 1.0)
    assert np.allclose(epipolar_weight(D, 2.0), np.exp(-D**2 / 8))


def test_epipolar_edge_cases():
    b = np.array([[10, 10, 20, 20.0]])
    assert normalized_epipolar_distance(np.zeros((3, 3)), b, b).tolist() == [[0.0]]
    assert normalized_epipolar_distance(np.eye(3), np.zeros((0, 4)), b).shape == (0, 1)
    assert epipolar_weight(np.array([[3.0]]), "std").tolist() == [[1.0]]
    with pytest.raises(ValueError):
        epipolar_weight(np.ones((2, 2)), "mean")
    with pytest.raises(ValueError):
        epipolar_weight(np.ones((2, 2)), 0.0)
    # degenerate (zero-size) boxes do not divide by zero
    zero = np.array([[5, 5, 5, 5.0]])
    assert np.all(np.isfinite(normalized_epipolar_distance(np.eye(3)[[1, 2, 0]], zero, zero)))


def test_half_resolution_features_keep_full_resolution_coordinates():
    T = pose(yaw_deg=10, t=(0.6, 0, 0.3))
    scene, K, img0, img1 = _two_views(6, T)
    full = extract_features(img0, "rootsift")
    half = extract_features(img0, "rootsift", scale=0.5)
    assert half.image_size == full.image_size == (W, H)
    assert half.keypoints[:, 0].max() > W * 0.8 and half.keypoints[:, 1].max() > H * 0.8
    res = estimate_fundamental(img0, img1, scale=0.5)
    assert res.ok, res.reason
    X = sample_plane_points(scene, np.random.default_rng(2), 1000)
    x0, z0 = project(K, np.eye(4), X)
    x1, z1 = project(K, T, X)
    keep = (z0 > 0) & (z1 > 0) & np.all((x0 >= 0) & (x0 < [W, H]) & (x1 >= 0) & (x1 < [W, H]), 1)
    assert np.median(symmetric_epipolar_distance(res.F, x0[keep], x1[keep])) < 1.0
    with pytest.raises(ValueError, match="scale"):
        extract_features(img0, scale=1.5)


def _dense_reference_matches(f0, f1, ratio=0.8):
    """The former full-matrix matcher, kept here as the reference the blocked one must equal."""
    d0, d1 = f0.descriptors.astype(np.float32), f1.descriptors.astype(np.float32)
    dist = (d0 * d0).sum(1)[:, None] + (d1 * d1).sum(1)[None, :] - 2.0 * (d0 @ d1.T)
    np.maximum(dist, 0.0, out=dist)
    rows = np.arange(len(d0))
    best, back = dist.argmin(1), dist.argmin(0)
    first = np.sqrt(dist[rows, best])
    dist[rows, best] = np.inf
    keep = (first < ratio * np.sqrt(dist.min(1))) & (back[best] == rows)
    return f0.keypoints[keep], f1.keypoints[best[keep]]


@pytest.mark.parametrize("block", [1 << 22, 5000, 1])
def test_blocked_matching_equals_the_full_distance_matrix(monkeypatch, block):
    from objcd_ros.geometry import features as feats

    _, _, img0, img1 = _two_views(3, pose(yaw_deg=8, t=(0.5, 0, 0.3)))
    f0, f1 = extract_features(img0), extract_features(img1)
    assert len(f0) > 500 and len(f1) > 500
    ref0, ref1 = _dense_reference_matches(f0, f1)
    # a small block forces many row blocks (1: one row at a time)
    orig = feats._nearest_two
    monkeypatch.setattr(feats, "_nearest_two", lambda a, b: orig(a, b, block_elements=block))
    m0, m1 = feats.match_features(f0, f1)
    assert len(ref0) > 100
    np.testing.assert_array_equal(m0, ref0)
    np.testing.assert_array_equal(m1, ref1)


def test_estimator_refuses_nonpositive_threshold_and_feature_count():
    _, _, img0, img1 = _two_views(3, pose(yaw_deg=8, t=(0.5, 0, 0.3)))
    for kw in ({"threshold": 0.0}, {"threshold": -1.0}, {"threshold": float("nan")},
               {"max_features": 0}, {"max_features": -5}):
        with pytest.raises(ValueError, match="threshold|max_features"):
            estimate_fundamental(img0, img1, **kw)
    with pytest.raises(ValueError, match="max_features"):
        extract_features(img0, max_features=0)
