"""Benchmark: estimate_fundamental at 640x480, with and without precomputed keyframe features.

Prints median times and accuracy (median symmetric epipolar distance to the true
correspondences, px) for each configuration, and ratios against OpenCV's plain
8-point RANSAC (SIFT features, FM_RANSAC) measured in the same run.

    .venv/bin/python bench/geometry.py [--pairs 8] [--repeat 3]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from objcd_ros.geometry import estimate_fundamental, extract_features, symmetric_epipolar_distance
from objcd_ros.geometry.synthetic import (intrinsics, pose, project, render, sample_plane_points,
                                          street_scene)

W, H = 640, 480
CONFIGS = [  # (label, feature, estimator, detection scale, max features)
    ("baseline sift+opencv-8pt-ransac", "sift", "ransac8", 1.0, 2000),
    ("sift+opencv-usac-magsac", "sift", "magsac", 1.0, 2000),
    ("rootsift+poselib (default)", "rootsift", "poselib", 1.0, 2000),
    ("rootsift+poselib half-res", "rootsift", "poselib", 0.5, 2000),
    ("orb+poselib", "orb", "poselib", 1.0, 2000),
    ("orb+poselib 1000 feats", "orb", "poselib", 1.0, 1000),
]


def make_pairs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    K = intrinsics(W, H)
    pairs = []
    for _ in range(n):
        scene = street_scene(rng)
        T = pose(yaw_deg=rng.uniform(-20, 20), pitch_deg=rng.uniform(-3, 3),
                 roll_deg=rng.uniform(-3, 3), t=(rng.uniform(-1, 1), rng.uniform(-0.2, 0.2),
                                                  rng.uniform(0, 1)))
        img0 = render(scene, K, np.eye(4), (W, H))
        img1 = render(scene, K, T, (W, H))
        img1 = np.clip(img1 * rng.uniform(0.7, 1.2) + rng.normal(0, 3, img1.shape), 0, 255)
        X = sample_plane_points(scene, rng, 2000)
        x0, z0 = project(K, np.eye(4), X)
        x1, z1 = project(K, T, X)
        keep = (z0 > 0) & (z1 > 0) & np.all((x0 >= 0) & (x0 < [W, H]) & (x1 >= 0) & (x1 < [W, H]), 1)
        pairs.append((img0, img1.astype(np.uint8), x0[keep], x1[keep]))
    return pairs


def run(pairs, feature: str, estimator: str, scale: float, nfeat: int, reuse: bool, repeat: int):
    times, errors, fails = [], [], 0
    for img0, img1, x0, x1 in pairs:
        f0 = extract_features(img0, feature, nfeat, scale) if reuse else None
        for _ in range(repeat):
            t = time.perf_counter()
            res = estimate_fundamental(None if reuse else img0, img1, features0=f0, feature=feature,
                                       estimator=estimator, scale=scale, max_features=nfeat)
            times.append(time.perf_counter() - t)
        if res.ok:
            errors.append(float(np.median(symmetric_epipolar_distance(res.F, x0, x1))))
        else:
            fails += 1
    return float(np.median(times)) * 1e3, float(np.median(errors)) if errors else float("nan"), fails


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    pairs = make_pairs(args.pairs, args.seed)
    print(f"estimate_fundamental, {W}x{H}, {args.pairs} synthetic street pairs, yaw up to 20 deg")
    base_t, base_e, _ = run(pairs, "sift", "ransac8", 1.0, 2000, False, args.repeat)
    print(f"{'configuration':36s} {'keyframe':>9s} {'ms':>7s} {'x base':>7s} {'err px':>7s} "
          f"{'x base':>7s} {'fails':>5s}")
    for i, (label, feature, estimator, scale, nfeat) in enumerate(CONFIGS):
        for reuse in (False, True):
            t, e, fails = (base_t, base_e, 0) if (i == 0 and not reuse) else run(
                pairs, feature, estimator, scale, nfeat, reuse, args.repeat)
            print(f"{label:36s} {'reused' if reuse else 'computed':>9s} {t:7.1f} {t / base_t:7.2f} "
                  f"{e:7.3f} {e / base_e:7.2f} {fails:5d}")
    print("goal: <= 30 ms median with reused keyframe features (2-core machine)")


if __name__ == "__main__":
    main()
