"""The object map's geometry: triangulation against known points, tracking over views (a run of
identical bollards along the street), visibility cases, the decision rules."""
from __future__ import annotations

import math

import numpy as np
import pytest

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping.config import MapConfig, map_field, set_value
from objcd_ros.mapping.evidence import Counts, Landmark, decide
from objcd_ros.mapping.geometry import (box_sides, centre, fit_box, position_sigma, project, projection_matrix,
                                        triangulate)
from objcd_ros.mapping.tracks import Detection, Tracker, View
from objcd_ros.mapping.visibility import (BEHIND, OCCLUDED, OUT_OF_FRAME, OUT_OF_RANGE, TOO_SMALL, VISIBLE,
                                          frustum_aabb, visibility)

K = intrinsics(640, 360, 90.0)
SIZE = (360, 640)


def _views(n: int, spacing: float = 3.0, y: float = -1.5, wobble: float = 1.0) -> list:
    """A survey along +x with the synthetic map run's heading wobble (degrees) and 0.1 m lateral wobble.
    (Exactly straight, a row of identical objects parallel to the path is ambiguous: every pairing of
    two views is a consistent scaled copy of the row; docs/map.md.)"""
    return [View(10**9 * k, K, camera_pose(k * spacing, y + 0.1 * wobble * math.sin(1.3 * k), 1.5,
                                           yaw=math.radians(wobble * math.sin(0.9 * k + 0.5))), SIZE, k)
            for k in range(n)]


def _box(X: np.ndarray, wh: tuple, v: View) -> np.ndarray | None:
    """The projected box of a front-facing w x h object centred at X (None when not in the image)."""
    p, z = project(X[None], v.K, v.T)
    if z[0] < 1.0:
        return None
    hw, hh = 0.5 * wh[0] * K[0, 0] / z[0], 0.5 * wh[1] * K[1, 1] / z[0]
    b = np.array([p[0, 0] - hw, p[0, 1] - hh, p[0, 0] + hw, p[0, 1] + hh])
    if b[0] < 3 or b[1] < 3 or b[2] > 637 or b[3] > 357:
        return None
    return b


def test_triangulation_recovers_known_points_and_sigma_grows_with_distance():
    rng = np.random.default_rng(0)
    views = _views(4)
    for _ in range(20):
        X = np.array([rng.uniform(10, 40), rng.uniform(-8, 8), rng.uniform(0, 4)])
        uv = np.array([project(X[None], v.K, v.T)[0][0] for v in views])
        Xh = triangulate(uv, [projection_matrix(v.K, v.T) for v in views])
        assert np.linalg.norm(Xh - X) < 1e-6
        noisy = uv + rng.normal(0, 0.5, uv.shape)
        assert np.linalg.norm(triangulate(noisy, [v.P for v in views]) - X) < 0.15 * np.linalg.norm(X - views[0].T[:3, 3])
    near = position_sigma(np.array([12.0, 5.0, 1.0]), [v.K for v in views], [v.T for v in views], 1.0)
    far = position_sigma(np.array([60.0, 5.0, 1.0]), [v.K for v in views], [v.T for v in views], 1.0)
    assert 0 < near < far
    # one view: no depth, the triangulation refuses
    assert triangulate(uv[:1], [views[0].P]) is None


def test_tracker_separates_a_run_of_identical_bollards_and_places_them():
    """Five identical bollards 1.6 m apart along the curb lie on one epipolar line of a forward-moving
    camera: two views alone cannot tell them apart; the tracker must still give one landmark each."""
    cfg = MapConfig()
    views = _views(10)
    objects = [np.array([12.0 + 1.6 * i, 3.0, 0.5]) for i in range(5)] + [np.array([20.0, -6.0, 2.5])]
    sizes = [(0.2, 1.0)] * 5 + [(0.6, 0.6)]
    cats = ["bollard"] * 5 + ["traffic_sign"]
    tr = Tracker(cfg)
    seq = []
    for v in views:
        dets, ids = [], []
        for i, (X, wh, c) in enumerate(zip(objects, sizes, cats)):
            b = _box(X, wh, v)
            if b is not None:
                dets.append(Detection(b, c))
                ids.append(i)
        seq.append((v, dets, ids))
    truth = {}
    for k, (v, dets, ids) in enumerate(seq):
        got = tr.add(v, dets, [(w, d) for w, d, _ in seq[max(0, k - 2):k] + seq[k + 1:k + 3]])
        for t, i in zip(got, ids):
            truth.setdefault(t, set()).add(i)
    tracks = tr.finish()
    ok = [t for t in tracks if t.ok]
    assert all(len(s) == 1 for s in truth.values()), truth  # no track mixes two objects
    assert len(ok) == len(objects)
    for t in ok:
        err = min(np.linalg.norm(t.X - X) for X in objects)
        assert err < 0.05 and t.sigma_m < 0.5
        assert t.size_m is not None and 0.1 < t.size_m[0] < 1.0


def test_landmark_of_an_object_with_depth_is_its_3d_centre():
    """A parked car (4.4 x 1.8 x 1.5 m, axis-aligned) passed on the left: its box centres' rays meet
    metres short of its centre (the near end looms larger); with box_position 1 (the default) the track
    keeps that point for association and reports the 3D box's centre."""
    cfg = MapConfig(box_position=1)
    views = _views(10)
    X, S = np.array([22.0, 4.0, 0.75]), np.array([4.4, 1.8, 1.5])
    seq = []
    for v in views:
        b, zmin = box_sides(X, S, v.K, v.T)
        if zmin > 1.0 and b[0] > 3 and b[1] > 3 and b[2] < 637 and b[3] < 357:
            seq.append((v, [Detection(b, "car")]))
    assert len(seq) >= 4
    ray = triangulate(centre(np.array([d[0].box for _, d in seq])), [v.P for v, _ in seq])
    assert np.linalg.norm(ray - X) > 0.5  # what the box centres alone say
    tr = Tracker(cfg)
    for k, (v, dets) in enumerate(seq):
        tr.add(v, dets, seq[max(0, k - 2):k] + seq[k + 1:k + 3])
    (t,) = [t for t in tr.finish() if t.ok]
    assert len(t.views) == len(seq)
    assert np.linalg.norm(t.centre - X) < 0.1 and np.linalg.norm(t.X - ray) < 0.05  # reported / associated
    tr = Tracker(MapConfig(box_position=0))  # box_position 0: no fit, the box-centre rays' point alone
    for k, (v, dets) in enumerate(seq):
        tr.add(v, dets, seq[max(0, k - 2):k] + seq[k + 1:k + 3])
    (t0,) = [t for t in tr.finish() if t.ok]
    assert t0.centre is None and np.array_equal(t0.X, t.X)
    fit = fit_box(np.array([d[0].box for _, d in seq]), [v.K for v, _ in seq], [v.T for v, _ in seq],
                  [v.size for v, _ in seq], ray, np.array([1.0, 1.0, 1.0]))
    assert fit is not None and np.linalg.norm(fit[0] - X) < 0.05 and np.allclose(fit[1], S, atol=0.2)
    # a side on the image border says nothing: the same fit with the first view's right side cut away
    cut = np.array([d[0].box for _, d in seq])
    cut[0, 2] = 639.0
    fit = fit_box(cut, [v.K for v, _ in seq], [v.T for v, _ in seq], [v.size for v, _ in seq], ray, S * 0 + 1)
    assert fit is not None and np.linalg.norm(fit[0] - X) < 0.05


def test_untriangulable_detection_stays_as_a_tentative_track():
    cfg = MapConfig()
    v = _views(1)
    tr = Tracker(cfg)
    tr.add(v[0], [Detection(np.array([100.0, 100, 130, 160]), "trash_bin")])
    (t,) = tr.finish()
    assert not t.ok and t.X is None and len(t.views) == 1


def test_visibility_cases():
    cfg = MapConfig()
    T = camera_pose(0.0, 0.0, 1.5)  # looking along +x
    X = np.array([
        [10.0, 0.0, 1.5],   # visible, straight ahead
        [-10.0, 0.0, 1.5],  # behind
        [200.0, 0.0, 1.5],  # beyond far_m
        [10.0, 30.0, 1.5],  # far to the left: out of frame
        [50.0, 2.0, 1.5],   # tiny at 50 m
        [20.0, 0.0, 1.5],   # straight behind the first one: occluded
        [20.0, -6.0, 1.5],  # visible, to the right
    ])
    S = np.array([[1.0, 1.0]] * 4 + [[0.05, 0.05], [1.0, 1.0], [1.0, 1.0]])
    vis = visibility(X, S, K, T, SIZE, cfg)
    assert vis.reason.tolist() == [VISIBLE, BEHIND, OUT_OF_RANGE, OUT_OF_FRAME, TOO_SMALL, OCCLUDED, VISIBLE]
    # the occluder alone: the far object is visible
    assert visibility(X[5:6], S[5:6], K, T, SIZE, cfg).reason[0] == VISIBLE
    lo, hi = frustum_aabb(K, T, SIZE, 60.0)
    assert lo[0] == pytest.approx(0.0) and hi[0] == pytest.approx(60.0)
    assert np.all(lo <= X[[0, 6]].min(0)) and np.all(hi >= X[[0, 6]].max(0))


def test_decision_rules():
    cfg = MapConfig()
    lm = Landmark("car", np.zeros(3), np.ones(2))
    assert decide(lm, Counts(same=1, missed=1), cfg) == ("UNOBSERVED", 0.0)
    assert decide(lm, Counts(same=8, changed=1, missed=1), cfg)[0] == "UNCHANGED"
    assert decide(lm, Counts(same=1, missed=9), cfg)[0] == "DISAPPEARED"
    assert decide(lm, Counts(same=2, changed=6, missed=2), cfg)[0] == "CHANGED"
    assert decide(lm, Counts(same=2, changed=2, missed=2), cfg)[0] == "UNCHANGED"
    status, conf = decide(lm, Counts(same=1, missed=19), cfg)
    assert status == "DISAPPEARED" and 0.9 < conf <= 1.0
    tentative = Landmark("car", None, np.zeros(2))
    assert decide(tentative, Counts(same=2), cfg)[0] == "UNOBSERVED"  # too few views along its survey ray
    assert decide(tentative, Counts(same=10), cfg)[0] == "UNCHANGED"  # seen on its ray (rays.py)
    assert decide(tentative, Counts(same=1, missed=9), cfg)[0] == "DISAPPEARED"
    new = Landmark("bench", np.zeros(3), np.ones(2), origin="drive", survey_views=4)
    assert decide(new, Counts(appeared=3), cfg)[0] == "APPEARED"
    unseen = Landmark("bench", np.zeros(3), np.ones(2), origin="drive", survey_views=0)
    assert decide(unseen, Counts(appeared=3), cfg)[0] == "UNOBSERVED"
    for s, c, m in [(3, 0, 0), (0, 5, 0), (0, 0, 7), (4, 4, 4)]:
        assert 0.0 <= decide(lm, Counts(s, c, m), cfg)[1] <= 1.0


def test_map_settings_by_name():
    cfg = MapConfig()
    assert map_field("track_gate") == "track_gate" and map_field("map_track_gate") == "track_gate"
    assert map_field("gamma") == ""
    set_value(cfg, "min_visible", "5")
    assert cfg.min_visible == 5
    with pytest.raises(ValueError, match="min_visible"):
        set_value(cfg, "min_visible", "2.5")
    with pytest.raises(ValueError, match="track_gate"):
        set_value(cfg, "track_gate", "-1")
    assert math.isfinite(cfg.track_gate)
