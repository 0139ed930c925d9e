"""The map's accuracy rules with exact geometry (known camera poses, known 3D points, no model):
tentative survey landmarks decided along their keyframe ray, detected objects in front that hide a
landmark, two objects seen side by side, replacement only where the old object was, and the map's
own floor on the change score."""
from __future__ import annotations

import math

import numpy as np
import pytest

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping import update as U
from objcd_ros.mapping.build import write_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Landmark, Observation
from objcd_ros.mapping.geometry import project
from objcd_ros.mapping.observe import LiveFrame, Observer
from objcd_ros.mapping.store import MapStore
from objcd_ros.mapping.tracks import View
from objcd_ros.mapping.visibility import VISIBLE, covered_by, visibility

K = intrinsics(640, 360, 90.0)
SIZE = (360, 640)
KEYS = [View(10**9 * k, K, camera_pose(3.0 * k, -1.0, 1.5, yaw=math.radians(math.sin(k))), SIZE, k) for k in range(8)]


def _box(X, wh, T):
    p, z = project(np.asarray(X, float)[None], K, T)
    hw, hh = 0.5 * wh[0] * K[0, 0] / z[0], 0.5 * wh[1] * K[1, 1] / z[0]
    return np.array([p[0, 0] - hw, p[0, 1] - hh, p[0, 0] + hw, p[0, 1] + hh])


def _inside(b):
    return b is not None and b[0] >= 1 and b[1] >= 1 and b[2] <= 639 and b[3] <= 359


def _survey(db, objects, tentative=(), once=()):
    """objects: name -> (X, (w, h), category) positioned; tentative: names seen in keyframes 0 and 1 only
    (too little parallax for a position); once: names seen in keyframe 0 only."""
    lms = []
    for name, (X, wh, cat) in objects.items():
        if name in tentative or name in once:
            keys = KEYS[:1] if name in once else KEYS[:2]
            lm = Landmark(cat, None, np.zeros(2), views=len(keys))
            lm.observations = [Observation("map", v.stamp_ns, tuple(_box(X, wh, v.T)), cat) for v in keys]
        else:
            lm = Landmark(cat, np.asarray(X, float), np.array(wh), 0.05, None, views=3)
            lm.observations = [Observation("map", v.stamp_ns, tuple(_box(X, wh, v.T)), cat) for v in KEYS[:3]]
        lms.append(lm)
    write_survey(db, "/survey", "fp", [(v, "cam") for v in KEYS], lms, {})
    with MapStore(db) as st:
        return {name: lm.id for lm, name in zip(st.landmarks(), objects)}


def _drive(objects, frames=25, extra=()):
    """Live frames along the street seeing ``objects`` (name -> (X, wh, category)) and ``extra`` boxes
    (callables T -> (box, category) or None)."""
    out = []
    for i in range(frames):
        T = camera_pose(8.0 + 0.6 * i, -1.3 + 0.3 * math.sin(i / 3), 1.45, yaw=math.radians(6 * math.sin(i / 4)))
        boxes, cats = [], []
        for X, wh, cat in objects.values():
            b = _box(X, wh, T)
            if _inside(b) and project(np.asarray(X, float)[None], K, T)[1][0] > 1:
                boxes.append(b)
                cats.append(cat)
        for f in extra:
            r = f(T)
            if r is not None:
                boxes.append(r[0])
                cats.append(r[1])
        out.append(LiveFrame(View(5 * 10**9 + i * 10**8, K, T, SIZE, i), np.array(boxes).reshape(-1, 4), cats,
                             np.ones(len(boxes)), None))
    return out


def _run(db, frames, cfg=None):
    cfg = cfg or MapConfig()
    store = MapStore(db)
    obs = Observer(cfg, U.LandmarkCache(store), cfg.live_max_gap)
    for lf in frames:
        obs.step(lf)
    summ = U.DriveSummary(bag="d")
    new = U._candidates(obs, store, cfg, summ)
    U.write_drive(store, "/d", "drive-fp", obs, new, cfg, summ, [1])
    status = {lm.id: lm.status for lm in store.landmarks()}
    born = [lm for lm in store.landmarks() if lm.origin == "drive"]
    store.close()
    return obs, status, born


BINS = {"bin_a": ((25.0, 4.0, 1.0), (0.8, 1.0), "trash_bin"), "bin_b": ((35.0, 4.5, 1.0), (0.8, 1.0), "trash_bin")}
LONE = ((22.0, -3.5, 1.0), (0.8, 1.0), "trash_bin")  # seen by keyframe 0 only: a tentative landmark


def test_tentative_landmark_disappears_along_its_ray(tmp_path):
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "lone": LONE}, tentative=("lone",))
    obs, status, born = _run(db, _drive(BINS))
    assert obs.evidence[ids["lone"]].missed >= 3 and obs.evidence[ids["lone"]].same == 0
    assert status[ids["lone"]] == "DISAPPEARED"
    assert status[ids["bin_a"]] == "UNCHANGED" and not born
    import os
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "map", "show", db], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr  # a confirmed change without a position is shown, not a traceback
    assert "DISAPPEARED" in r.stdout and "tentative" in r.stdout


def test_a_single_survey_detection_is_not_missed(tmp_path):
    """Seen by one keyframe only, it may be a detector's phantom: its absence proves nothing."""
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "lone": LONE}, once=("lone",))
    obs, status, born = _run(db, _drive(BINS))
    assert ids["lone"] not in obs.evidence and status[ids["lone"]] == "UNOBSERVED"
    obs, status, born = _run(str(tmp_path / "m.db"), _drive({**BINS, "lone": LONE}))
    assert obs.evidence[ids["lone"]].same >= 3  # seen on its ray it still is


def test_tentative_landmark_seen_on_its_ray_is_unchanged_and_explains_its_detections(tmp_path):
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "lone": LONE}, tentative=("lone",))
    obs, status, born = _run(db, _drive({**BINS, "lone": LONE}))
    assert obs.evidence[ids["lone"]].same >= 3 and obs.evidence[ids["lone"]].missed == 0
    assert status[ids["lone"]] == "UNCHANGED"
    assert not born  # its detections are the tentative landmark's, not a new object


def test_detected_object_in_front_hides_a_landmark(tmp_path):
    """A parked van (not in the map) in front of a sign: the sign is not missed behind it."""
    sign = ((30.0, -4.5, 1.2), (0.6, 0.6), "traffic_sign")
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "sign": sign})

    def van(T):
        b = _box((26.0, -4.0, 1.2), (3.0, 2.4), T)
        return (b, "car") if _inside(b) else None

    hidden = [lf for lf in _drive(BINS, extra=[van])]
    obs, status, _ = _run(db, hidden)
    assert obs.evidence.get(ids["sign"]) is None or obs.evidence[ids["sign"]].missed <= 2
    assert status[ids["sign"]] != "DISAPPEARED"


def test_occluders_argument_keeps_alternatives_from_hiding_each_other():
    """Depths along one viewing ray (sizes growing with depth: the same image box) are alternatives for
    one object: they must not occlude each other, only the given occluders do."""
    cfg = MapConfig()
    T = KEYS[0].T
    d = np.linalg.solve(K, np.array([400.0, 200.0, 1.0]))
    z = np.array([10.0, 20.0, 30.0])
    ray = (d[None] * z[:, None]) @ T[:3, :3].T + T[:3, 3]
    sizes = np.stack([0.05 * z, 0.05 * z], 1)
    together = visibility(ray, sizes, K, T, SIZE, cfg)
    assert together.reason[0] == VISIBLE and not together.visible[1:].any()  # as objects: the nearest hides
    apart = visibility(ray, sizes, K, T, SIZE, cfg, occluders=(np.zeros((0, 3)), np.zeros((0, 2))))
    assert apart.visible.all()
    wall = visibility(ray, sizes, K, T, SIZE, cfg, occluders=((d * 5.0) @ T[:3, :3].T + T[:3, 3], [[3.0, 3.0]]))
    assert not wall.visible.any()


@pytest.mark.parametrize("old, new", [
    (((30.0, 3.0, 0.6), (0.4, 1.2), "bollard"), ((30.0, 4.2, 0.6), (0.4, 1.2), "bollard")),  # beside it
    (((20.0, 3.0, 0.6), (0.6, 1.2), "bollard"), ((21.2, 3.0, 0.6), (0.6, 1.2), "bollard")),  # next in a row
])
def test_two_bollards_side_by_side_are_two_objects(tmp_path, old, new):
    """A bollard appears 1.2 m from a mapped one: both are seen in the same frames, so the mapped one
    does not explain it (a duplicate would be seen alone). Next in a row along the street, the survey
    (looking along the street) has the mapped one's keyframe boxes where the new one would be: a radius
    (1.5 m) or a survey detection near its projection explained it away. Only the same object explains
    a candidate (update.same_object: its views and the landmark's keyframe boxes triangulate together;
    or update.overlaps: the two overlap on the ground)."""
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "old": old})
    obs, status, born = _run(db, _drive({**BINS, "old": old, "new": new}))
    assert status[ids["old"]] == "UNCHANGED"
    assert [lm.category for lm in born] == ["bollard"] and born[0].status == "APPEARED"
    assert float(np.linalg.norm(born[0].X - np.array(new[0]))) < 0.3


def test_a_pedestrian_beside_a_removed_street_light_did_not_replace_it(tmp_path):
    light = ((30.0, -4.0, 3.5), (0.5, 7.0), "street_light")
    ped = ((30.0, -1.2, 0.9), (0.5, 1.8), "pedestrian")  # 3.9 m away: within the light's radius, not the pedestrian's
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "light": light})
    obs, status, born = _run(db, _drive({**BINS, "ped": ped}))
    assert status[ids["light"]] == "DISAPPEARED"
    assert [lm.category for lm in born] == ["pedestrian"]


def _scored(db, ids, score, cfg):
    """One landmark seen in every frame; the change net gives ``score`` against its own keyframe box."""
    X, wh, cat = BINS["bin_a"]
    frames = _drive(BINS)
    kb = np.array([_box(X, wh, KEYS[0].T)])
    for lf in frames:
        lf.kf_stamp_ns, lf.kf_boxes, lf.P = KEYS[0].stamp_ns, kb, np.zeros((1, len(lf.boxes)))
        lf.change_distance = lambda ki, li: np.full(len(ki), score)
        lf.change_threshold = 0.5
    return _run(db, frames, cfg)


def test_change_score_floor(tmp_path):
    cfg = MapConfig()
    db = str(tmp_path / "a.db")
    ids = _survey(db, BINS)
    obs, status, _ = _scored(db, ids, 0.6, cfg)  # above the model's 0.5, below the map's floor 0.7
    assert obs.evidence[ids["bin_a"]].changed == 0 and status[ids["bin_a"]] == "UNCHANGED"
    db = str(tmp_path / "b.db")
    ids = _survey(db, BINS)
    obs, status, _ = _scored(db, ids, 0.9, cfg)
    assert obs.evidence[ids["bin_a"]].changed >= 3 and status[ids["bin_a"]] == "CHANGED"


def test_another_category_needs_the_landmarks_shape():
    """A car's wide box where a street light (a tall box) projects is not the street light replaced:
    no association; a box of the light's shape of another category is (a replacement candidate)."""
    cfg = MapConfig()
    light = Landmark("street_light", np.array([30.0, -4.0, 3.5]), np.array([0.5, 7.0]), 0.05, id=1)
    obs = Observer(cfg, lambda lo, hi: [light])
    proj = np.array([[300.0, 60.0, 310.0, 200.0]])  # tall: 10 x 140
    wide = np.array([[235.0, 110.0, 375.0, 150.0]])  # same centre, 140 x 40
    tall = np.array([[298.0, 62.0, 312.0, 198.0]])
    v = KEYS[0]
    for boxes, cat, finite in ((wide, "car", False), (tall, "traffic_sign", True), (wide, "street_light", True)):
        lf = LiveFrame(v, boxes, [cat], np.ones(1), None)
        C = obs._costs([light], proj, lf)
        assert (C[0, 0] < 1e8) == finite, (cat, C)


def test_split_tracks_of_one_big_object_merge():
    cfg = MapConfig()

    def born(x, stamps):
        lm = Landmark("street_light", np.array([x, -4.0, 3.5]), np.array([0.5, 7.0]), 0.5, origin="drive",
                      views=len(stamps))
        lm.observations = [Observation("drive", s, (0, 0, 1, 1), "street_light", kind="appeared") for s in stamps]
        return lm

    out, merged = U.merge_split([born(30.0, range(0, 10)), born(36.0, range(10, 16))], cfg)
    assert merged == 1 and len(out) == 1 and len(out[0].observations) == 16 and out[0].X[0] == 30.0
    out, merged = U.merge_split([born(30.0, range(0, 10)), born(36.0, range(5, 16))], cfg)  # seen together: two
    assert merged == 0 and len(out) == 2
    out, merged = U.merge_split([born(30.0, range(0, 10)), born(60.0, range(10, 16))], cfg)  # far apart: two
    assert merged == 0 and len(out) == 2


def test_split_tracks_placed_with_uncertainty_merge_within_their_sigma():
    """A bollard's second track from a few far views (sigma 1.2 m) 3.4 m from its first was a second
    APPEARED on one object (street 24, drive 2): twice the explain radius (3 m) plus twice the combined
    sigma merges it; the same two tracks placed precisely stay two objects."""
    cfg = MapConfig()

    def born(x, stamps, sigma):
        lm = Landmark("bollard", np.array([x, -4.0, 0.5]), np.array([0.3, 0.9]), sigma, origin="drive",
                      views=len(stamps))
        lm.observations = [Observation("drive", s, (0, 0, 1, 1), "bollard", kind="appeared") for s in stamps]
        return lm

    out, merged = U.merge_split([born(30.0, range(0, 14), 0.05), born(33.4, range(20, 29), 1.15)], cfg)
    assert merged == 1 and len(out) == 1 and out[0].X[0] == 30.0
    out, merged = U.merge_split([born(30.0, range(0, 14), 0.05), born(33.4, range(20, 29), 0.05)], cfg)
    assert merged == 0 and len(out) == 2


def test_only_a_box_reaching_lower_hides():
    """Of two standing objects the nearer reaches lower in the image: a billboard behind a bollard (its
    bottom higher) does not hide it, a car in front (its bottom lower) does."""
    cfg = MapConfig()
    bollard = np.array([[300.0, 180.0, 310.0, 220.0]])
    behind = np.array([[260.0, 120.0, 360.0, 215.0]])
    front = np.array([[260.0, 150.0, 360.0, 240.0]])
    assert not covered_by(bollard, behind, cfg)[0]
    assert covered_by(bollard, front, cfg)[0]
    assert not covered_by(bollard, np.array([[301.0, 181.0, 309.0, 230.0]]), cfg)[0]  # not bigger: not a hider


def test_another_object_behind_a_removed_sign_is_no_change_of_the_sign(tmp_path):
    """A sign was removed; a car parked 6 m behind it (not in the map) projects next to the sign's place in
    every frame, so it is associated as "another category". Its views triangulate at the car, not at the
    sign: they are missed views of the sign (DISAPPEARED), not a change, and not the sign's observations."""
    sign = ((30.0, -4.5, 1.2), (0.6, 0.6), "traffic_sign")
    car = ((36.0, -5.4, 0.9), (3.0, 1.5), "car")
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "sign": sign})
    cfg = MapConfig()
    store = MapStore(db)
    obs = Observer(cfg, U.LandmarkCache(store), cfg.live_max_gap)
    for lf in _drive({**BINS, "car": car}):
        obs.step(lf)
    assert obs.changed_views[ids["sign"]]  # the car was taken for the sign ("another category") ...
    summ = U.DriveSummary(bag="d")
    U.finish_drive(store, "/d", "drive-fp", obs, cfg, summ, [1])
    lms = {lm.id: lm for lm in store.landmarks()}
    store.close()
    assert lms[ids["sign"]].status == "DISAPPEARED", (lms[ids["sign"]].status, obs.evidence[ids["sign"]])
    # ... and its views were moved to missed once they triangulated away from the sign
    assert obs.evidence[ids["sign"]].changed == 0 and summ.candidates["changed views of another object: missed"] >= 3
    assert not [o for o in obs.observations.get(ids["sign"], []) if o.category == "car"]
    assert lms[ids["bin_a"]].status == "UNCHANGED" and lms[ids["bin_b"]].status == "UNCHANGED"


def test_the_mapped_object_found_off_its_landmark_is_no_new_object(tmp_path):
    """The survey placed a bin 2 m off (its keyframe boxes are of the bin): the drive's detections are
    not associated with it, but they triangulate with its keyframe boxes: the same object, not new."""
    X, wh, cat = BINS["bin_a"]
    db = str(tmp_path / "m.db")
    ids = _survey(db, {"bin_b": BINS["bin_b"]})
    with MapStore(db) as st, st.transaction() as con:  # bin_a's landmark: its boxes, its position 1.2 m off
        lm = Landmark(cat, np.asarray(X, float) + [2.0, 0.0, 0.0], np.array(wh), 0.05, None, views=3)
        lm.observations = [Observation("map", v.stamp_ns, tuple(_box(X, wh, v.T)), cat) for v in KEYS[:6]]
        lid = st.insert_landmark(con, lm, 1)
        st.add_observations(con, lid, 1, lm.observations)
    obs, status, born = _run(db, _drive(BINS))
    assert not born


def _tentative_car(db, keys):
    """A survey with BINS and a parked car at x 20 the survey saw in ``keys`` but could not place."""
    car = ((20.0, 2.5, 0.8), (4.0, 1.6), "car")
    _survey(db, BINS)
    with MapStore(db) as st, st.transaction() as con:
        lm = Landmark("car", None, np.zeros(2), views=len(keys))
        lm.observations = [Observation("map", v.stamp_ns, tuple(_box(car[0], car[1], v.T)), "car") for v in keys]
        st.add_observations(con, st.insert_landmark(con, lm, 1), 1, lm.observations)
    return car


def test_a_new_object_the_survey_saw_only_behind_a_car_is_unobserved(tmp_path):
    """A bin appears behind a parked car (from the survey's path): every survey keyframe that would see
    its place has the car's detection in front of it, so the survey could not have seen it (UNOBSERVED,
    not APPEARED). The car is no positioned landmark, so only the keyframes' detections know it
    (update.survey_views with the survey's boxes, as visibility.covered_by for a live missed view)."""
    new = ((24.0, 3.3, 0.5), (0.8, 1.0), "trash_bin")
    db = str(tmp_path / "m.db")
    _tentative_car(db, KEYS)
    obs, status, born = _run(db, _drive({**BINS, "new": new}))
    assert [lm.category for lm in born] == ["trash_bin"] and born[0].status == "UNOBSERVED"
    db2 = str(tmp_path / "m2.db")  # the car in the first keyframes only: the later ones saw the place
    _tentative_car(db2, KEYS[:2])
    obs, status, born = _run(db2, _drive({**BINS, "new": new}))
    assert [lm.category for lm in born] == ["trash_bin"] and born[0].status == "APPEARED"


LIGHT = ((22.0, 4.0, 3.5), (0.6, 7.0), "street_light")


def test_a_bin_where_a_street_light_stood_replaced_it(tmp_path):
    """The new object stands on the old one's ground spot; their box centres are 3 m apart in height
    (update.ground_distance): a replacement (CHANGED), not a removal plus a new object."""
    new = ((22.0, 4.0, 0.5), (0.8, 1.0), "trash_bin")
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "light": LIGHT})
    obs, status, born = _run(db, _drive({**BINS, "new": new}))
    assert status[ids["light"]] == "CHANGED" and not born


def test_a_bin_at_the_foot_of_a_street_light_still_there_is_new(tmp_path):
    """The light is seen beside the bin (update.co_seen): the bin replaced nothing, also with the replace
    radius on the ground."""
    new = ((22.0, 3.4, 0.5), (0.8, 1.0), "trash_bin")
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "light": LIGHT})
    obs, status, born = _run(db, _drive({**BINS, "light": LIGHT, "new": new}))
    assert status[ids["light"]] == "UNCHANGED"
    assert [lm.category for lm in born] == ["trash_bin"] and born[0].status == "APPEARED"


def test_an_earlier_drives_new_object_found_again_off_its_place_is_seen(tmp_path):
    """An earlier drive placed a new bin 1.5 m off: this drive's boxes are not associated with it (it is
    missed there) but triangulate within twice its radius (update.seen_again): seen views, so it stays
    APPEARED instead of being decided transient (UNCHANGED) on missed views alone."""
    X, wh = (28.0, 3.0, 0.5), (0.8, 1.0)
    db = str(tmp_path / "m.db")
    _survey(db, BINS)
    with MapStore(db) as st, st.transaction() as con:
        lm = Landmark("trash_bin", np.asarray(X, float) + [0.0, 1.5, 0.0], np.array(wh), 0.1, None,
                      origin="drive", views=20, survey_views=5, status="APPEARED")
        lid = st.insert_landmark(con, lm, 1)
    obs, status, born = _run(db, _drive({**BINS, "new": (X, wh, "trash_bin")}))
    assert [b.id for b in born] == [lid] and obs.evidence[lid].same >= 5
    assert status[lid] == "APPEARED"


def _row(ax, bx, y=-4.0):
    return ((ax, y, 0.5), (0.8, 1.0), "trash_bin"), ((bx, y, 0.5), (0.8, 1.0), "trash_bin")


def test_a_removed_bin_does_not_keep_the_next_in_the_row_as_its_own(tmp_path):
    """Two bins 1.2 m apart in a row along the street; the nearer one was removed. Seen along the street the
    nearer landmark "occludes" the farther one (visibility's z-ordering), so the farther bin's detections were
    all the removed one's "same" views (UNCHANGED). Now the farther bin's own landmark takes them."""
    a, b = _row(30.0, 31.2)
    db = str(tmp_path / "m.db")
    ids = _survey(db, {"bin_b": BINS["bin_b"], "a": a, "b": b})
    obs, status, born = _run(db, _drive({"bin_b": BINS["bin_b"], "b": b}, frames=12))
    assert obs.evidence[ids["a"]].same == 0 and obs.evidence[ids["a"]].missed >= 10
    assert status[ids["a"]] == "DISAPPEARED" and status[ids["b"]] == "UNCHANGED" and not born
    db = str(tmp_path / "m2.db")
    ids = _survey(db, {"bin_b": BINS["bin_b"], "a": a, "b": b})
    obs, status, born = _run(db, _drive({"bin_b": BINS["bin_b"], "a": a, "b": b}, frames=12))
    assert status[ids["a"]] == "UNCHANGED" and obs.evidence[ids["a"]].missed == 0  # both there: both seen


def test_a_fragment_of_one_objects_survey_track_keeps_its_views(tmp_path):
    """One bin, two survey landmarks that never shared a keyframe (the survey's track of it broke in two, one
    placed 1.2 m nearer): its detections are nearer the farther one's projection, but the nearer one is no
    second object: it keeps them too, and is not decided DISAPPEARED."""
    a, b = _row(30.0, 31.2)
    db = str(tmp_path / "m.db")
    lms = []
    for (X, wh, cat), keys in ((a, KEYS[:3]), (b, KEYS[3:6])):
        lm = Landmark(cat, np.asarray(X, float), np.array(wh), 0.05, None, views=3)
        lm.observations = [Observation("map", v.stamp_ns, tuple(_box(b[0], wh, v.T)), cat) for v in keys]
        lms.append(lm)
    write_survey(db, "/survey", "fp", [(v, "cam") for v in KEYS], lms, {})
    with MapStore(db) as st:
        ia, ib = (lm.id for lm in st.landmarks())
    obs, status, born = _run(db, _drive({"b": b}, frames=12))
    assert obs.evidence[ib].same >= 10 and obs.evidence[ia].same >= 10
    assert status[ia] == "UNCHANGED" and status[ib] == "UNCHANGED"


def test_a_new_bin_on_a_removed_bins_ray_is_no_sight_of_it(tmp_path):
    """A tentative bin (two survey views, no position) was removed; a new bin 8 m farther and 1.5 m nearer the
    path lies on its ray's image in 10 frames, so the ray took it as "same". The new bin's track (its live
    views alone) triangulates where it does not explain the survey boxes: those views leave the tentative
    landmark (missed: DISAPPEARED) and the new bin is APPEARED. A bin that lies on the ray itself stays the
    tentative one's (one survey baseline cannot tell)."""
    new = ((30.0, -3.0, 1.0), (0.8, 1.0), "trash_bin")
    db = str(tmp_path / "m.db")
    ids = _survey(db, {**BINS, "lone": LONE}, tentative=("lone",))
    obs, status, born = _run(db, _drive({**BINS, "new": new}))
    assert obs.evidence[ids["lone"]].same == 0 and obs.ray_withdrawn >= 5
    assert status[ids["lone"]] == "DISAPPEARED"
    assert [b.status for b in born] == ["APPEARED"] and np.linalg.norm(born[0].X - new[0]) < 0.5
    on_ray = ((29.6, -4.5, 1.0), (0.8, 1.0), "trash_bin")  # on the ray from keyframe 1 at 1.4 times the depth
    db = str(tmp_path / "m2.db")
    ids = _survey(db, {**BINS, "lone": LONE}, tentative=("lone",))
    obs, status, born = _run(db, _drive({**BINS, "new": on_ray}))
    assert status[ids["lone"]] == "UNCHANGED" and not born and obs.ray_withdrawn == 0


def test_a_removed_bin_does_not_take_the_next_bins_detection_in_a_chain(tmp_path):
    """Bins at 30 and 33 m in a row, the first removed, a new bin (not mapped) at 36 m. The Hungarian
    matches as many pairs as it can: the removed bin took the 33 m bin's detection while the 33 m bin took
    the new one's. The pair of a detection nearer another mapped bin that took a detection is dropped: the
    removed bin is missed."""
    a, b = _row(30.0, 33.0)
    x = ((36.0, -4.0, 0.5), (0.8, 1.0), "trash_bin")
    db = str(tmp_path / "m.db")
    ids = _survey(db, {"bin_b": BINS["bin_b"], "a": a, "b": b})
    obs, status, born = _run(db, _drive({"bin_b": BINS["bin_b"], "b": b, "x": x}, frames=12))
    assert obs.evidence[ids["a"]].same == 0 and status[ids["a"]] == "DISAPPEARED"
    assert status[ids["b"]] == "UNCHANGED"
    db = str(tmp_path / "m2.db")
    ids = _survey(db, {"bin_b": BINS["bin_b"], "a": a, "b": b})
    obs, status, born = _run(db, _drive({"bin_b": BINS["bin_b"], "a": a, "b": b, "x": x}, frames=12))
    assert status[ids["a"]] == "UNCHANGED" and status[ids["b"]] == "UNCHANGED"  # all there: none missed


def test_landmarks_placed_less_well_than_they_are_apart_keep_the_assignment(tmp_path):
    """The same row of bins, but both landmarks placed with a 1-sigma of 1.5 m (a detector's survey landmark
    from few views): their projections are nearer than their uncertainty, so which is nearer a detection
    says nothing; the assignment stands (the removed bin is not decided from it)."""
    a, b = _row(30.0, 31.2)
    db = str(tmp_path / "m.db")
    lms = []
    for X, wh, cat in (BINS["bin_b"], a, b):
        lm = Landmark(cat, np.asarray(X, float), np.array(wh), 1.5, None, views=3)
        lm.observations = [Observation("map", v.stamp_ns, tuple(_box(X, wh, v.T)), cat) for v in KEYS[:3]]
        lms.append(lm)
    write_survey(db, "/survey", "fp", [(v, "cam") for v in KEYS], lms, {})
    with MapStore(db) as st:
        _ib, ia, _i = (lm.id for lm in st.landmarks())
    obs, status, born = _run(db, _drive({"bin_b": BINS["bin_b"], "b": b}, frames=12))
    assert obs.evidence[ia].same >= 10 and status[ia] != "DISAPPEARED"


SIGN = ((30.0, -4.5, 1.2), (0.6, 0.6), "traffic_sign")


def _survey_from(db, objects):
    """objects: (X, (w, h), category, keyframes, sigma) positioned landmarks seen in those keyframes."""
    lms = []
    for X, wh, cat, keys, sigma in objects:
        lm = Landmark(cat, np.asarray(X, float), np.array(wh), sigma, None, views=len(keys))
        lm.observations = [Observation("map", v.stamp_ns, tuple(_box(X, wh, v.T)), cat) for v in keys]
        lms.append(lm)
    write_survey(db, "/survey", "fp", [(v, "cam") for v in KEYS], lms, {})
    with MapStore(db) as st:
        return [lm.id for lm in st.landmarks()]


def _near_drive(objects, x0=12.0, frames=20, dx=0.4):
    """Live frames from x0 on, nearer the objects than ``_drive``'s (objects: (X, wh, category))."""
    out = []
    for i in range(frames):
        T = camera_pose(x0 + dx * i, -1.3 + 0.3 * math.sin(i / 3), 1.45, yaw=math.radians(6 * math.sin(i / 4)))
        seen = [(_box(X, wh, T), cat) for X, wh, cat in objects if project(np.asarray(X, float)[None], K, T)[1][0] > 1]
        seen = [(b, c) for b, c in seen if _inside(b)]
        out.append(LiveFrame(View(5 * 10**9 + i * 10**8, K, T, SIZE, i), np.array([b for b, _ in seen]).reshape(-1, 4),
                             [c for _, c in seen], np.ones(len(seen)), None))
    return out


def test_a_moved_sign_is_a_removal_and_a_new_sign(tmp_path):
    """A sign surveyed at 30 m was moved 1.8 m on along the street. Its landmark took every detection of the
    moved sign as "same" (within the association gate of its projection): UNCHANGED, nothing new. Those same
    views triangulate 1.8 m on, where their point does not project into the sign's survey boxes and the
    landmark's position does not project into their boxes (``update.elsewhere``): they leave the landmark
    (missed: DISAPPEARED) and are a new object (APPEARED) at the moved sign."""
    (X, wh, cat), bin_b = SIGN, BINS["bin_b"]
    moved = ((X[0] + 1.8, X[1], X[2]), wh, cat)
    db = str(tmp_path / "m.db")
    ids = _survey_from(db, [(X, wh, cat, KEYS[5:8], 0.05), (*bin_b, KEYS[:3], 0.05)])
    obs, status, born = _run(db, _near_drive([moved, bin_b]))
    assert obs.evidence[ids[0]].same == 0 and obs.evidence[ids[0]].missed >= 10
    assert status[ids[0]] == "DISAPPEARED" and status[ids[1]] == "UNCHANGED"
    assert [b.status for b in born] == ["APPEARED"] and np.linalg.norm(born[0].X - moved[0]) < 0.3
    assert not [o for o in obs.observations.get(ids[0], []) if o.source == "drive"]
    db = str(tmp_path / "m2.db")  # the sign where it was: its own views stay its own
    ids = _survey_from(db, [(X, wh, cat, KEYS[5:8], 0.05), (*bin_b, KEYS[:3], 0.05)])
    obs, status, born = _run(db, _near_drive([SIGN, bin_b]))
    assert obs.evidence[ids[0]].same >= 15 and status[ids[0]] == "UNCHANGED" and not born


def test_a_landmark_placed_less_well_than_the_move_keeps_its_views(tmp_path):
    """The same moved sign, its landmark's position 1-sigma 1 m: 1.8 m is within twice that, the two cannot
    be told apart as two objects (``update.overlaps``), so its same views stay its own."""
    (X, wh, cat), bin_b = SIGN, BINS["bin_b"]
    db = str(tmp_path / "m.db")
    ids = _survey_from(db, [(X, wh, cat, KEYS[5:8], 1.0), (*bin_b, KEYS[:3], 0.05)])
    obs, status, born = _run(db, _near_drive([((X[0] + 1.8, X[1], X[2]), wh, cat), bin_b]))
    assert obs.evidence[ids[0]].same >= 15 and status[ids[0]] == "UNCHANGED" and not born


def test_drive_views_triangulated_off_along_their_rays_are_the_landmarks_own():
    """A big object's drive views triangulate metres off along their rays (their box centres shift as the
    camera passes): that point projects off the survey boxes, but the landmark's own position projects
    into every drive box; one object, not ``elsewhere``. A point 1.8 m on along the street fails both."""
    from objcd_ros.mapping.tracks import Detection, Track

    cfg = MapConfig()
    X, wh, cat = (30.0, -4.5, 1.2), (0.6, 0.6), "traffic_sign"
    lm = Landmark(cat, np.asarray(X, float), np.array(wh), 0.05, None, views=3)
    lm.observations = [Observation("map", v.stamp_ns, tuple(_box(X, wh, v.T)), cat) for v in KEYS[5:8]]
    keyframes = {v.stamp_ns: (v.size, v.K, v.T) for v in KEYS}
    frames = _near_drive([(X, wh, cat)])
    t = Track([f.view for f in frames], [Detection(f.boxes[0], cat) for f in frames])
    cams = np.array([f.view.T[:3, 3] for f in frames])
    ray = np.asarray(X) - cams.mean(0)
    t.X = np.asarray(X) - 6.0 * ray / np.linalg.norm(ray)  # 6 m nearer along the drive's mean ray
    survey = [(o.box, keyframes[o.stamp_ns][1], keyframes[o.stamp_ns][2]) for o in lm.observations]
    assert U._median_reprojection(t.X, survey, cfg) > cfg.track_gate  # the survey boxes alone would say "elsewhere"
    assert not U.elsewhere(t, lm, keyframes, cfg)
    moved = (X[0] + 1.8, X[1], X[2])
    frames = _near_drive([(moved, wh, cat)])
    t = Track([f.view for f in frames], [Detection(f.boxes[0], cat) for f in frames], X=np.array(moved))
    assert U.elsewhere(t, lm, keyframes, cfg)
