"""The vectorised ray check (``rays.RaySet``: every tentative landmark's ray in view at once) gives
exactly the answers of the per-ray check (``RayLandmark.evidence`` on each ray with a sample in or near
the view, the observer's loop before), on random streets, live frames, occluders and owned detections;
and the tentative index's ray extent holds every sample ``ray_landmark`` places."""
from __future__ import annotations

import math
from collections import Counter

import numpy as np

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Landmark, Observation
from objcd_ros.mapping.geometry import project
from objcd_ros.mapping.rays import RaySet, ray_extent, ray_landmark, search_box

W, H = 640, 360
K = intrinsics(W, H, 90.0)
CATS = ("traffic_sign", "trash_bin", "bollard")


def _box(X, wh, T):
    p, z = project(np.asarray(X, float)[None], K, T)
    hw, hh = 0.5 * wh[0] * K[0, 0] / z[0], 0.5 * wh[1] * K[1, 1] / z[0]
    return (p[0, 0] - hw, p[0, 1] - hh, p[0, 0] + hw, p[0, 1] + hh)


def _street(rng, n=40):
    """Tentative landmarks seen from one to three keyframes along a street, their rays."""
    keys = {10**9 * k: ((H, W), K, camera_pose(3.0 * k, -1.5, 1.5, yaw=math.radians(rng.uniform(-3, 3))))
            for k in range(20)}
    stamps = sorted(keys)
    rays, truth = [], []
    for i in range(n):
        X = np.array([rng.uniform(10, 60), rng.choice([-1, 1]) * rng.uniform(3, 9), rng.uniform(0.3, 2.5)])
        wh = (rng.uniform(0.3, 1.5), rng.uniform(0.5, 2.0))
        k0 = int(max(0, min(len(stamps) - 3, (X[0] - rng.uniform(8, 20)) // 3)))
        obs = []
        for s in stamps[k0:k0 + int(rng.integers(1, 4))]:
            b = np.array(_box(X, wh, keys[s][2])) + rng.normal(0, 0.5, 4)
            if b[0] > 3 and b[1] > 3 and b[2] < W - 3 and b[3] < H - 3:
                obs.append(Observation("map", s, tuple(b), CATS[i % 3]))
        lm = Landmark(CATS[i % 3], None, np.zeros(2), id=i + 1, observations=obs)
        r = ray_landmark(lm, keys, {c: 1.0 for c in CATS}, MapConfig())
        if r is not None:
            rays.append(r)
            truth.append((X, wh))
    return keys, rays, truth


def _frame(rng, rays, truth):
    """A live pose along the street, detections at some objects and some clutter, occluders, owners."""
    T = camera_pose(rng.uniform(0, 40), rng.uniform(-2.5, -0.5), 1.5, yaw=math.radians(rng.uniform(-25, 25)))
    boxes, cats = [], []
    for r, (X, wh) in zip(rays, truth):
        if project(X[None], K, T)[1][0] > 1 and rng.random() < 0.5:
            boxes.append(np.array(_box(X, wh, T)) + rng.normal(0, 2, 4))
            cats.append(r.lm.category if rng.random() < 0.85 else CATS[int(rng.integers(3))])
    for _ in range(int(rng.integers(0, 6))):
        x0, y0, s = rng.uniform(0, W - 60), rng.uniform(0, H - 60), rng.uniform(8, 120)
        boxes.append(np.array([x0, y0, x0 + s, y0 + 1.3 * s]))
        cats.append(CATS[int(rng.integers(3))])
    occ = (np.array([[rng.uniform(5, 60), rng.uniform(-8, 8), 1.0] for _ in range(int(rng.integers(0, 8)))]
                    ).reshape(-1, 3), rng.uniform(0.5, 4, (0, 2)))
    occ = (occ[0], rng.uniform(0.5, 4, (len(occ[0]), 2)))
    owners = [None if rng.random() < 0.6 else (truth[int(rng.integers(len(truth)))][0] if rng.random() < 0.5
                                               else np.array([rng.uniform(5, 60), rng.uniform(-8, 8), 1.0]))
              for _ in boxes]
    if rng.random() < 0.3:
        owners = owners[:len(owners) // 2]  # fewer owners than detections (the observer allows it)
    return T, np.array(boxes).reshape(-1, 4), cats, occ, owners


def _per_ray(rays, boxes, cats, T, occ, cfg, owners):
    """The per-ray path (observe.Observer._ray_evidence before RaySet): one call per ray in view."""
    pts = np.concatenate([r.points for r in rays])
    of = np.concatenate([np.full(len(r.points), k) for k, r in enumerate(rays)])
    uv, z = project(pts, K, T)
    near = (z > cfg.near_m) & (np.abs(uv[:, 0] - 0.5 * W) < W) & (np.abs(uv[:, 1] - 0.5 * H) < H)
    out = []
    for k in np.unique(of[near]):
        kind, j = rays[int(k)].evidence(boxes, cats, K, T, (H, W), occ, cfg, owners)
        if kind:
            out.append((int(k), kind, j))
    return out


def test_rayset_gives_the_per_ray_answers_on_random_cases():
    rng = np.random.default_rng(7)
    kinds: Counter = Counter()
    for case in range(12):
        cfg = MapConfig()
        if case % 3 == 1:
            cfg.ray_min_views_missed = 1
        if case % 5 == 2:
            cfg.assoc_gate, cfg.size_ratio_gate = 2.0, 3.0
        _keys, rays, truth = _street(rng)
        batch = RaySet(rays)
        for _ in range(15):
            T, boxes, cats, occ, owners = _frame(rng, rays, truth)
            want = _per_ray(rays, boxes, cats, T, occ, cfg, owners)
            got = batch.evidence(boxes, cats, K, T, (H, W), occ, cfg, owners)
            assert got == want, (case, got, want)
            kinds.update(k for _, k, _ in got)
    # the cases reach both answers often (else the comparison would prove little)
    assert kinds["same"] >= 100 and kinds["missed"] >= 100, kinds


def test_empty_rayset_and_frame_without_detections():
    cfg = MapConfig()
    assert RaySet([]).evidence(np.zeros((0, 4)), [], K, camera_pose(0, 0, 1.5), (H, W),
                               (np.zeros((0, 3)), np.zeros((0, 2))), cfg) == []
    rng = np.random.default_rng(3)
    _keys, rays, truth = _street(rng)
    cfg.ray_min_views_missed = 1
    for _ in range(20):
        T = camera_pose(rng.uniform(0, 40), -1.5, 1.5, yaw=math.radians(rng.uniform(-20, 20)))
        occ = (np.zeros((0, 3)), np.zeros((0, 2)))
        assert RaySet(rays).evidence(np.zeros((0, 4)), [], K, T, (H, W), occ, cfg) == \
            _per_ray(rays, np.zeros((0, 4)), [], T, occ, cfg, [])


def test_ray_extent_and_search_box_hold_every_sample_that_can_give_evidence():
    rng = np.random.default_rng(11)
    keys, rays, _truth = _street(rng, 60)
    cfg = MapConfig()
    for r in rays:
        obs = [o for o in r.lm.observations if o.stamp_ns in keys]
        lo, hi = ray_extent([o.box for o in obs], [keys[o.stamp_ns][1:] for o in obs], cfg.far_m)
        assert np.all(r.points >= lo - 1e-9) and np.all(r.points <= hi + 1e-9)
    for _ in range(50):  # every sample in front, in or near the image and within far_m is in the box
        T = camera_pose(rng.uniform(0, 40), -1.5, 1.5, yaw=math.radians(rng.uniform(-40, 40)))
        lo, hi = search_box(K, T, (H, W), cfg)
        pts = np.concatenate([r.points for r in rays])
        uv, z = project(pts, K, T)
        near = (z > cfg.near_m) & (z <= cfg.far_m) & (np.abs(uv[:, 0] - 0.5 * W) < W) & \
            (np.abs(uv[:, 1] - 0.5 * H) < H)
        assert np.all((pts[near] >= lo - 1e-9) & (pts[near] <= hi + 1e-9))
