"""One rotation homography for training, evaluation and serving (no train/serve skew)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest


def _serving_frames(sample, T_world_key):
    """The keyframe and live Frames the node would build for a training sample: world poses
    consistent with the sample's T_0to1 (T_0to1 = inv(T_world_live) @ T_world_key)."""
    from objcd_ros.pipeline import Frame

    T_world_live = T_world_key @ np.linalg.inv(sample.T_0to1)
    key = Frame(stamp_ns=1, frame_id="map_cam", image=sample.image0, K=sample.K0, pose=T_world_key)
    live = Frame(stamp_ns=2, frame_id="cam", image=sample.image1, K=sample.K1, pose=T_world_live)
    return key, live


@pytest.mark.parametrize("set_id", [1, 3])
def test_training_evaluation_and_serving_compute_the_same_H(set_id):
    pytest.importorskip("torch")
    from objcd_ros.data import SynthConfig, generate_pair
    from objcd_ros.data.camera import camera_pose
    from objcd_ros.model import ModelConfig
    from objcd_ros.pipeline.fundamental import rotation_homography_from_poses
    from objcd_ros.train.batch import training_pair
    from objcd_ros.train.evaluate import _H

    s = generate_pair(3, 0, set_id, SynthConfig(width=160, height=96))
    # different intrinsics per view, so a swapped K0 / K1 anywhere shows
    K1 = s.K1.copy()
    K1[0, 0] *= 1.3
    K1[1, 2] += 7.0
    s = dataclasses.replace(s, K1=K1)
    T_world_key = camera_pose(12.0, -1.5, 1.4, yaw=0.3, pitch=0.05)
    key, live = _serving_frames(s, T_world_key)
    serving = rotation_homography_from_poses(key, live, float("inf"))
    training = training_pair(s)["H"].numpy()
    evaluation = _H(s, ModelConfig(position_prior="homography", homography_max_baseline=float("inf")))
    assert serving is not None and np.allclose(training, serving, atol=1e-9)
    assert np.allclose(evaluation, serving, atol=1e-9)
    # both gate on the same baseline
    b = float(np.linalg.norm(s.T_0to1[:3, 3]))
    assert training_pair(s)["baseline"] == pytest.approx(b)
    for limit in ((0.5 * b, 2.0 * b) if b > 1e-3 else (1.0,)):  # set 1: the same place, no baseline
        cfg = ModelConfig(position_prior="homography", homography_max_baseline=limit)
        assert (rotation_homography_from_poses(key, live, limit) is None) == (_H(s, cfg) is None) == (b > limit)


def test_rotation_homography_maps_a_ray_when_the_camera_only_rotates():
    from objcd_ros.geometry import relative_pose, rotation_homography

    K0 = np.array([[300.0, 0, 160], [0, 310.0, 90], [0, 0, 1]])
    K1 = np.array([[420.0, 0, 150], [0, 400.0, 100], [0, 0, 1]])
    c, s_ = np.cos(0.2), np.sin(0.2)
    T_world_live = np.eye(4)
    T_world_live[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]
    H = rotation_homography(K0, K1, relative_pose(np.eye(4), T_world_live))
    X = np.array([0.3, -0.1, 5.0])  # keyframe camera = world frame
    p, q = H @ (K0 @ X), K1 @ (np.linalg.inv(T_world_live) @ np.r_[X, 1.0])[:3]
    assert np.allclose(p[:2] / p[2], q[:2] / q[2], atol=1e-6)
    moved = T_world_live.copy()
    moved[:3, 3] = [2.0, 0, 0]
    assert rotation_homography(K0, K1, relative_pose(np.eye(4), moved), max_baseline=1.0) is None
