"""Survey landmark purity: fragments of one object rejoin it (Tracker.absorb), a look-alike's view does not, a
near object's border-cut box is no view of a far one."""
from __future__ import annotations

import math

import numpy as np

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping.build import survey_landmarks
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.geometry import project
from objcd_ros.mapping.tracks import Detection, Tracker, View

K = intrinsics(640, 360, 90.0)
SIZE = (360, 640)


def _views(n: int, spacing: float = 3.0) -> list:
    """A survey along +x with a small heading and lateral wobble (test_mapping_geometry's)."""
    return [View(10**9 * k, K, camera_pose(k * spacing, -1.5 + 0.1 * math.sin(1.3 * k), 1.5,
                                           yaw=math.radians(math.sin(0.9 * k + 0.5))), SIZE, k)
            for k in range(n)]


def _box(X: np.ndarray, wh: tuple, v: View):
    p, z = project(X[None], v.K, v.T)
    if z[0] < 1.0:
        return None
    hw, hh = 0.5 * wh[0] * K[0, 0] / z[0], 0.5 * wh[1] * K[1, 1] / z[0]
    b = np.array([p[0, 0] - hw, p[0, 1] - hh, p[0, 0] + hw, p[0, 1] + hh])
    return None if b[0] < 3 or b[1] < 3 or b[2] > 637 or b[3] > 357 else b


def _survey(objects, hidden=(), spacing: float = 3.0, wh=(0.6, 1.0)):
    """(view, frame id, detections) of a bin per object, minus the (view, object) pairs in ``hidden``."""
    out = []
    for v in _views(12, spacing):
        dets = [Detection(b, "trash_bin") for i, X in enumerate(objects)
                if (v.index, i) not in hidden and (b := _box(X, wh, v)) is not None]
        out.append((v, "camera", dets))
    return out


def _tracks(survey, absorb: bool, cfg: MapConfig = None):
    tr = Tracker(cfg or MapConfig())
    for k, (v, _f, dets) in enumerate(survey):
        tr.add(v, dets, [(w, d) for w, _g, d in survey[max(0, k - 2):k] + survey[k + 1:k + 3]])
    tr.finish()
    moved = tr.absorb() if absorb else 0
    return tr.tracks, moved


def test_a_bin_hidden_for_five_keyframes_is_one_landmark():
    """A bin seen in keyframes 0-4 (40-28 m ahead: too little parallax to place it), hidden in 5-9 (longer
    than max_gap_views), seen in 10-11 (placed): the tracker makes two tracks; the tentative one's views fit
    the placed one's point and join it."""
    X = np.array([40.0, 4.0, 0.5])
    survey = _survey([X], hidden={(k, 0) for k in range(5, 10)})
    before, _ = _tracks(survey, absorb=False)
    assert sorted((len(t.views), t.ok) for t in before) == [(2, True), (5, False)]
    after, moved = _tracks(survey, absorb=True)
    assert moved == 5
    (t,) = after
    assert t.ok and len(t.views) == 7 and np.linalg.norm(t.X - X) < 0.05
    (lm,) = survey_landmarks(survey, MapConfig(survey_absorb=1))  # the survey's landmarks with survey_absorb
    assert lm.views == 7 and lm.X is not None
    assert sorted(lm.views for lm in survey_landmarks(survey, MapConfig())) == [2, 5]  # the default: without


def test_a_view_two_anchors_fit_stays_where_it_is():
    """Two bins 0.5 m apart seen in keyframes 0-2, hidden in 3-7, then one detection in keyframe 8: halfway
    between their boxes, both tracks fit it and it moves to neither; on one bin's box, it joins that bin."""
    A, B = np.array([20.0, 5.0, 0.5]), np.array([20.0, 5.5, 0.5])
    survey = _survey([A, B], hidden={(k, i) for k in range(3, 12) for i in (0, 1)}, spacing=1.5)
    v = survey[8][0]
    ba, bb = _box(A, (0.6, 1.0), v), _box(B, (0.6, 1.0), v)
    survey[8] = (v, "camera", [Detection(0.5 * (ba + bb), "trash_bin")])
    tracks, moved = _tracks(survey, absorb=True)
    assert moved == 0 and sorted(len(t.views) for t in tracks) == [1, 3, 3]
    survey[8] = (v, "camera", [Detection(ba, "trash_bin")])
    tracks, moved = _tracks(survey, absorb=True)
    assert moved == 1
    (a,) = [t for t in tracks if len(t.views) == 4]
    assert a.ok and np.linalg.norm(a.X - A) < 0.05


def test_another_objects_view_on_the_ray_does_not_move():
    """A bin seen in keyframes 0-2, then in keyframe 8 one box on the image of its point but of a bin 2.5 times
    as far (another bin on the same ray): the joint fit's size gate keeps it out; the bin's own box joins."""
    X = np.array([20.0, 5.0, 0.5])
    survey = _survey([X], hidden={(k, 0) for k in range(3, 12)}, spacing=1.5)
    v = survey[8][0]
    far = _box(v.T[:3, 3] + 2.5 * (X - v.T[:3, 3]), (0.6, 1.0), v)
    for box, moves in ((far, 0), (_box(X, (0.6, 1.0), v), 1)):
        survey[8] = (v, "camera", [Detection(box, "trash_bin")])
        tracks, moved = _tracks(survey, absorb=True)
        assert moved == moves
        assert sorted((len(t.views), t.ok) for t in tracks) == ([(1, False), (3, True)] if moves == 0 else [(4, True)])


def test_a_view_that_would_unplace_its_track_stays():
    """A 2 x 3 m object placed from keyframes 0-4 (sigma 1.8 m), then a near view (keyframe 10, a 52 px box)
    whose box is off by 0.55 box sizes: within the reprojection gates, but the joint point's sigma at that
    pixel error exceeds max_sigma_m (the track would turn tentative): the view stays apart. Its exact box
    joins."""
    X, wh = np.array([30.0, 5.0, 1.5]), (2.0, 3.0)
    survey = _survey([X], hidden={(k, 0) for k in range(5, 12)}, spacing=1.5, wh=wh)
    v = survey[10][0]
    b = _box(X, wh, v)
    shift = 0.55 * math.sqrt((b[2] - b[0]) * (b[3] - b[1]))
    for box, moves in ((b + np.array([shift, 0.0, shift, 0.0]), 0), (b, 1)):
        survey[10] = (v, "camera", [Detection(box, "trash_bin")])
        tracks, moved = _tracks(survey, absorb=True)
        assert moved == moves
        assert sorted((len(t.views), t.ok) for t in tracks) == ([(1, False), (5, True)] if moves == 0 else [(6, True)])


def test_a_near_objects_cut_box_is_no_view_of_a_far_one():
    """A car 40 m ahead tracked over keyframes 0-6; in keyframe 3 its detection is missing and a near car's
    box cut by the right image border is there (its centre within the loose gate of a cut box): at the far
    car's depth that box is a car many times its size. A cut box may be smaller than the whole, never larger: with
    cut_box_size it stays apart, the far car's track keeps its six views."""
    X, wh = np.array([40.0, 3.0, 0.8]), (1.8, 1.5)
    views = _views(7)
    survey = [(v, "camera", [Detection(_box(X, wh, v), "car")]) for v in views]
    v = views[3]
    p = project(X[None], v.K, v.T)[0][0]
    cut = np.array([p[0] - 20.0, p[1] - 100.0, 639.0, p[1] + 100.0])  # 300+ px wide, on the border
    survey[3] = (v, "camera", [Detection(cut, "car")])
    tracks, _ = _tracks(survey, absorb=False, cfg=MapConfig(cut_box_size=1))
    assert sorted((len(t.views), t.ok) for t in tracks) == [(1, False), (6, True)]
    (t,) = [t for t in tracks if t.ok]
    assert np.linalg.norm(t.X - X) < 0.05
    tracks, _ = _tracks(survey, absorb=False)  # the default: the cut box is left out of the size check
    assert [len(t.views) for t in tracks] == [7]


def test_a_single_view_does_not_join_a_two_view_track():
    """Two views fix a point and a third view of about that place always fits it (in a row of look-alikes,
    a neighbour's): a bin placed from keyframes 0-1 alone and one more box of it in keyframe 6 stay apart.
    One side of a join needs 3 views (here the cost: it is the same bin)."""
    X = np.array([14.0, 3.0, 0.5])
    survey = _survey([X], hidden={(k, 0) for k in range(2, 12) if k != 6}, spacing=1.5)
    tracks, moved = _tracks(survey, absorb=True)
    assert moved == 0
    assert sorted((len(t.views), t.ok) for t in tracks) == [(1, False), (2, True)]
    a = [t for t in tracks if t.ok][0]
    s = [t for t in tracks if not t.ok][0]
    assert Tracker(MapConfig())._fits(a, s.views, s.dets)  # the fit alone would join them
