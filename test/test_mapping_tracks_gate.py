"""The tracker's vectorised gate (``tracks.gate_all``: every open track against a view's detections in
one numpy pass) gives exactly the per-track answers of ``tracks._gate`` on random cases (tracks with a
point in front of and behind the camera, single-view rays crossing the camera plane or behind it,
multi-view tracks without a point), and a tracker stepped with the per-track gate makes the same tracks."""
from __future__ import annotations

import math

import numpy as np

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.geometry import box_size, centre, project
from objcd_ros.mapping.tracks import Detection, Track, Tracker, View, _gate, gate_all

W, H = 640, 360
K = intrinsics(W, H, 90.0)
CATS = ("traffic_sign", "trash_bin", "bollard")


def _view(rng, index=0):
    return View(int(rng.integers(1, 10**12)), K, camera_pose(rng.uniform(0, 30), rng.uniform(-3, 3), 1.5,
                                                               yaw=math.radians(rng.uniform(-180, 180))),
                (H, W), index)


def _det(rng):
    x0, y0, s = rng.uniform(-20, W - 20), rng.uniform(-20, H - 20), rng.uniform(4, 150)
    return Detection(np.array([x0, y0, x0 + s, y0 + rng.uniform(0.5, 2.0) * s]), CATS[int(rng.integers(3))])


def _tracks(rng, n):
    out = []
    for _ in range(n):
        kind = rng.integers(4)
        t = Track([_view(rng)], [_det(rng)])
        if kind == 0:  # a point (anywhere: in front of or behind the new view)
            t.views.append(_view(rng))
            t.dets.append(_det(rng))
            t.X = np.array([rng.uniform(-20, 50), rng.uniform(-15, 15), rng.uniform(-1, 4)])
        elif kind == 1:  # two views, no point: every detection passes
            t.views.append(_view(rng))
            t.dets.append(_det(rng))
        elif kind == 2:  # a single view near the new camera: its ray may cross the camera plane
            T = camera_pose(rng.uniform(0, 30), rng.uniform(-3, 3), 1.5, yaw=math.radians(rng.uniform(-180, 180)))
            t.views = [View(1, K, T, (H, W))]
        out.append(t)
    return out


def test_gate_all_equals_the_per_track_gate_on_random_cases():
    rng = np.random.default_rng(15)
    cfgs = [MapConfig(), MapConfig(track_gate=0.2, near_m=0.5, far_m=40.0), MapConfig(track_gate=3.0)]
    kinds = set()
    for case in range(400):
        cfg = cfgs[case % len(cfgs)]
        view = _view(rng)
        tracks = _tracks(rng, int(rng.integers(0, 30)))
        boxes = np.array([_det(rng).box for _ in range(int(rng.integers(0, 25)))]).reshape(-1, 4)
        if len(boxes) and tracks and rng.random() < 0.5:  # detections on some tracks' points and rays
            for t in tracks[: len(boxes)]:
                X = t.X if t.X is not None else t.views[0].T[:3, 3] + rng.uniform(2, 60) * (
                    np.linalg.solve(t.views[0].K, np.append(centre(t.dets[0].box), 1.0)) @ t.views[0].T[:3, :3].T)
                p, z = project(np.asarray(X)[None], view.K, view.T)
                if z[0] > 0.5:
                    k = int(rng.integers(len(boxes)))
                    s = box_size(boxes[k])
                    boxes[k] = np.r_[p[0] - s / 2, p[0] + s / 2] + rng.normal(0, 0.3 * s, 4)
        cs, bs = centre(boxes), box_size(boxes)
        got = gate_all(tracks, view, cs, bs, cfg)
        assert got.shape == (len(tracks), len(boxes))
        for r, t in enumerate(tracks):
            want = _gate(t, view, cs, bs, cfg)
            assert np.array_equal(got[r], want), (case, r)
            kinds.add((t.X is not None, len(t.views), bool(want.any()), bool(want.all())))
    # every branch was met, with and without detections passing
    assert {(True, 2, True, False), (False, 2, True, True), (False, 1, True, False), (False, 1, False, True)} <= kinds


def test_gate_all_on_the_gate_edge():
    """With ``track_gate`` 0.5 the gate's limit is the box size itself: sizes set to a track's exact
    distances (its point's or its ray's) pass, one ulp less fails, in both: the vectorised gate computes the
    very floats of the per-track one."""
    rng = np.random.default_rng(17)
    cfg = MapConfig(track_gate=0.5)
    met = 0
    for case in range(80):
        view = _view(rng)
        tracks = [t for t in _tracks(rng, 8) if t.X is not None or len(t.views) == 1]
        cs = centre(np.array([_det(rng).box for _ in range(int(rng.integers(1, 20)))]))
        for r, t in enumerate(tracks):
            big = _gate(t, view, cs, np.full(len(cs), 1e12), cfg)
            if not big.any():
                continue  # behind the camera: no distance
            lo, hi = np.zeros(len(cs)), np.full(len(cs), 1e12)
            for _ in range(200):  # bisect each detection's distance to the float: the largest failing size
                mid = 0.5 * (lo + hi)
                ok = _gate(t, view, cs, mid, cfg)
                hi, lo = np.where(ok, mid, hi), np.where(ok, lo, mid)
            for sizes, want in ((hi, True), (np.nextafter(hi, 0), False)):
                got = gate_all(tracks, view, cs, sizes, cfg)[r]
                assert np.array_equal(_gate(t, view, cs, sizes, cfg)[big], np.full(big.sum(), want)), case
                assert np.array_equal(got, _gate(t, view, cs, sizes, cfg)), (case, r)
            met += 1
    assert met > 100


class PerTrackTracker(Tracker):
    """The tracker with the gate called once per open track (``add`` before ``gate_all``)."""

    def add(self, view, dets, ahead=()):
        import objcd_ros.mapping.tracks as tr

        def per_track(tracks, v, cs, bs, cfg):
            return np.array([_gate(t, v, cs, bs, cfg) for t in tracks]).reshape(len(tracks), len(cs))

        saved, tr.gate_all = tr.gate_all, per_track
        try:
            return super().add(view, dets, ahead)
        finally:
            tr.gate_all = saved


def test_tracker_with_the_vectorised_gate_makes_the_per_track_tracks():
    rng = np.random.default_rng(16)
    objs = [(np.array([rng.uniform(8, 60), rng.choice([-1, 1]) * rng.uniform(3, 8), rng.uniform(0.3, 2.5)]),
             CATS[i % 3]) for i in range(25)]
    views = [View(10**9 * k, K, camera_pose(2.0 * k, -1.5, 1.5, yaw=math.radians(3 * math.sin(k))), (H, W), k)
             for k in range(20)]
    a, b = Tracker(MapConfig(), max_gap=4), PerTrackTracker(MapConfig(), max_gap=4)
    for v in views:
        dets = []
        for X, c in objs:
            p, z = project(X[None], v.K, v.T)
            if z[0] > 1 and 0 < p[0, 0] < W and 0 < p[0, 1] < H and rng.random() < 0.8:
                s = 0.8 * K[0, 0] / z[0]
                dets.append(Detection(np.r_[p[0] - s / 2, p[0] + s / 2] + rng.normal(0, 0.5, 4), c))
        for _ in range(3):
            dets.append(_det(rng))
        assert a.add(v, dets) == b.add(v, dets)
    assert len(a.tracks) == len(b.tracks) and sum(len(t.views) > 1 for t in a.tracks) > 10


class FullScanTracker(Tracker):
    """The tracker scanning every track for the open ones at each view (before ``_open_tracks``' list)."""

    def _open_tracks(self, index):
        return [i for i, t in enumerate(self.tracks) if index - t.last_index <= self.max_gap]


def test_open_track_list_gives_the_full_scan_tracks_also_out_of_order():
    rng = np.random.default_rng(18)
    objs = [np.array([rng.uniform(8, 80), rng.choice([-1, 1]) * rng.uniform(3, 8), rng.uniform(0.3, 2.5)])
            for _ in range(30)]
    for order in ("ascending", "shuffled"):
        idx = list(range(40))
        if order == "shuffled":  # views a few late (k, k+1, k+3, k+4, k+2: within the gap), far late, repeated
            idx = [j for k in range(0, 40, 5) for j in (k, k + 1, k + 3, k + 4, k + 2)]
            idx.insert(20, idx[10])
            idx.insert(30, 3)
        a, b = Tracker(MapConfig(), max_gap=3), FullScanTracker(MapConfig(), max_gap=3)
        for k in idx:
            v = View(10**9 * k, K, camera_pose(1.5 * k, -1.5, 1.5), (H, W), k)
            dets = []
            for i, X in enumerate(objs):
                p, z = project(X[None], v.K, v.T)
                if z[0] > 1 and 0 < p[0, 0] < W and 0 < p[0, 1] < H and rng.random() < 0.5:
                    s = 0.8 * K[0, 0] / z[0]
                    dets.append(Detection(np.r_[p[0] - s / 2, p[0] + s / 2] + rng.normal(0, 0.5, 4), CATS[i % 3]))
            assert a.add(v, dets) == b.add(v, dets), (order, k)
        assert [[w.index for w in t.views] for t in a.finish()] == [[w.index for w in t.views] for t in b.finish()]
        assert sum(len(t.views) > 2 for t in a.tracks) > 5
