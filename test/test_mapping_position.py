"""Two points per landmark, on both backends: a wide object seen off-centre (a parked car passed on the
left) keeps its box-centre rays' point for association, projection and visibility, so a drive associates it
exactly as with that point alone (``box_position`` 0), and reports the centre of its fitted 3D box
(store, export, ``map history``, the index, the node's held landmarks); a store of schema 4 (one point)
migrates to 5 with its rows kept and the association point filled from the position."""
from __future__ import annotations

import math

import numpy as np
from objcd_ros.cli import main as objcd
from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping import live as L
from objcd_ros.mapping import update as U
from objcd_ros.mapping.build import survey_landmarks, write_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.export import iter_records
from objcd_ros.mapping.geometry import box_sides, centre, project
from objcd_ros.mapping.observe import LiveFrame, Observer
from objcd_ros.mapping.schema import SCHEMA_VERSION
from objcd_ros.mapping.store import open_store
from objcd_ros.mapping.tracks import Detection, View

from pg_server import pg_server  # noqa: F401  (the session's PostgreSQL server)
from test_mapping_backends import _content, spec  # noqa: F401  (spec: a new store on each backend)
from test_mapping_store_bounds import UNDO_5, _survey, to_version

K = intrinsics(640, 360, 90.0)
SIZE = (360, 640)
CAR, CAR_SIZE = np.array([22.0, 4.0, 0.75]), np.array([4.4, 1.8, 1.5])  # axis-aligned, left of the path
BIN, BIN_SIZE = np.array([30.0, -4.0, 0.5]), np.array([0.6, 0.6, 1.0])  # a narrow object on the right


def _inside(b: np.ndarray) -> bool:
    return b[0] > 3 and b[1] > 3 and b[2] < 637 and b[3] < 357


def _dets(T: np.ndarray) -> list:
    """The boxes of the car and the bin in a view (the images of their 3D boxes), those in the image."""
    out = []
    for X, S, cat in ((CAR, CAR_SIZE, "car"), (BIN, BIN_SIZE, "trash_bin")):
        b, zmin = box_sides(X, S, K, T)
        if zmin > 1.0 and _inside(b):
            out.append(Detection(b, cat, 0.9, None, len(out)))
    return out


def _survey_of_two(db: str, box_position: int) -> list:
    """The survey along +x (heading wobble 1 degree), tracked and triangulated by the real code; its landmarks."""
    survey = []
    for k in range(10):
        v = View(10**9 * (k + 1), K, camera_pose(3.0 * k, -1.5 + 0.1 * math.sin(1.3 * k), 1.5,
                                                 yaw=math.radians(math.sin(0.9 * k + 0.5))), SIZE, k)
        survey.append((v, "cam", _dets(v.T)))
    lms = survey_landmarks(survey, MapConfig(box_position=box_position))
    write_survey(db, "/survey", "survey-fp", [(v, f) for v, f, _ in survey], lms, {})
    return lms


def _drive() -> list:
    """A drive one day later (another lane, another wobble) seeing both objects."""
    out = []
    for i in range(16):
        T = camera_pose(1.0 + 1.5 * i, -1.0 + 0.2 * math.sin(i / 2), 1.4, yaw=math.radians(2 * math.sin(i / 3)))
        d = _dets(T)
        out.append(LiveFrame(View(10**12 + i, K, T, SIZE, i), np.array([x.box for x in d]).reshape(-1, 4),
                             [x.category for x in d], np.full(len(d), 0.9), None))
    return out


def _observe(db: str) -> Observer:
    with open_store(db) as st:
        obs = Observer(MapConfig(), U.LandmarkCache(st))
        for lf in _drive():
            obs.step(lf)
    return obs


def test_a_wide_object_seen_off_centre_associates_as_before_and_reports_its_3d_centre(spec, tmp_path,  # noqa: F811
                                                                                      capsys):
    lms = _survey_of_two(spec, 1)
    car = next(lm for lm in lms if lm.category == "car")
    assert car.X is not None and car.centre is not None
    assert np.linalg.norm(car.centre - CAR) < 0.1  # the fitted 3D centre
    assert np.linalg.norm(car.X - CAR) > 0.5  # the box-centre rays meet metres short of it
    one = str(tmp_path / "ONE.db")
    (car0,) = [lm for lm in _survey_of_two(one, 0) if lm.category == "car"]  # box_position 0: one point
    assert car0.centre is None and np.array_equal(car0.X, car.X)

    # the drive associates exactly as with the box-centre point alone: the same evidence, the same views
    obs, obs0 = _observe(spec), _observe(one)
    with open_store(spec) as st:
        (sc,) = [lm for lm in st.landmarks(with_survey_obs=True) if lm.category == "car"]
        assert np.allclose(sc.X, car.X) and np.allclose(sc.position, car.centre)
        assert obs.evidence == obs0.evidence and obs.observations == obs0.observations
        ev = obs.evidence[sc.id]
        assert ev.same >= 8 and ev.changed == 0 and ev.missed <= 1, ev  # (a view whose box the border cuts)
        # ... which the 3D centre would not give: its images lie farther from the live box centres
        frames = [lf for lf in _drive() if "car" in lf.categories]
        off = [[float(np.linalg.norm(project(P[None], lf.view.K, lf.view.T)[0][0]
                                     - centre(lf.boxes[lf.categories.index("car")])))
                for lf in frames] for P in (sc.X, sc.position)]
        assert np.mean(off[0]) < np.mean(off[1])
        # the index holds both points (a query at the reported position finds it), the association point
        # and its size as the visibility query's auxiliary columns
        for P in (sc.X, sc.position):
            assert sc.id in st.ids_in_box(P - 0.05, P + 0.05)
        ids, X, _S = st.positions(np.array([sc.id]))
        assert ids.tolist() == [sc.id] and np.allclose(X[0], sc.X)
        held = L.HeldLandmarks(st.landmarks(with_survey_obs=True))
        for P in (sc.X, sc.position):
            assert [lm.id for lm in held(P - 0.05, P + 0.05)] == st.ids_in_box(P - 0.05, P + 0.05)
    # reported: the export, evaluation's input, and map history give the 3D centre
    rec = next(r for r in iter_records(spec) if r["category"] == "car")
    assert np.allclose(rec["position"], car.centre)
    rec0 = next(r for r in iter_records(one) if r["category"] == "car")
    assert np.allclose(rec0["position"], car0.X)
    capsys.readouterr()
    assert objcd(["map", "history", spec, str(sc.id)]) == 0
    assert "at ({:.2f}, {:.2f}, {:.2f})".format(*car.centre) in capsys.readouterr().out


def test_a_schema_4_store_migrates_with_its_rows_and_the_position_as_association_point(spec):  # noqa: F811
    _survey(spec)
    before, records = _content(spec), list(iter_records(spec))
    with open_store(spec) as st:
        to_version(st, 4, *UNDO_5)  # the store as schema 4 wrote it: one point per landmark
    with open_store(spec) as st:  # opening migrates
        if spec.startswith("postgresql"):
            assert dict(st.con.execute("SELECT key, value FROM meta").fetchall())["schema_version"] == "5"
        else:
            assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 5
        rows = st.con.execute("SELECT x, y, z, assoc_x, assoc_y, assoc_z FROM landmarks ORDER BY id").fetchall()
        assert any(r[0] is not None for r in rows) and any(r[0] is None for r in rows)
        assert all(r[:3] == r[3:] for r in rows)  # filled from the position (NULL while tentative)
        for lm in st.landmarks():
            assert (lm.X is None) == (lm.position is None) and (lm.X is None or np.array_equal(lm.X, lm.position))
    assert _content(spec) == before and list(iter_records(spec)) == records  # every row kept

