"""The map store's bounds, on both backends (SQLite and a real PostgreSQL): tentative survey landmarks
indexed by their keyframe rays (``tentative_rtree``) so a drive or a node reads only those near its path,
with exactly the evidence of reading them all; a store of schema version 2 migrates (its tentative
landmarks indexed); a landmark with a million survey observation rows (SQLite; 200,000 on PostgreSQL) is read capped at
``MAX_SURVEY_OBS`` (counted, said in one line); and the visible-landmark query with its bounds-only
cull gives the full scan's answer."""
from __future__ import annotations

import math

import numpy as np
import pytest

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping import live as L
from objcd_ros.mapping import update as U
from objcd_ros.mapping.build import write_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Landmark, Observation
from objcd_ros.mapping.geometry import project
from objcd_ros.mapping.observe import LiveFrame, Observer, visible_ids
from objcd_ros.mapping.rays import search_box
from objcd_ros.mapping.schema import MAX_SURVEY_OBS, SCHEMA_VERSION
from objcd_ros.mapping.store import open_store
from objcd_ros.mapping.tracks import View
from objcd_ros.mapping.visibility import visibility

from pg_server import pg_server  # noqa: F401  (the session's PostgreSQL server)
from test_mapping_backends import spec  # noqa: F401  (a new store: file or fresh PostgreSQL database)

W, H = 640, 360
K = intrinsics(W, H, 90.0)
SIZE = (H, W)
CATS = ("traffic_sign", "trash_bin", "bollard")
RAY_BOXES = "SELECT id, min_x, max_x, min_y, max_y, min_z, max_z FROM tentative_rtree ORDER BY id"
STREETS = (0.0, 2000.0)  # two streets far apart: a drive on the first never needs the second's landmarks


def _box(X, wh, T):
    p, z = project(np.asarray(X, float)[None], K, T)
    hw, hh = 0.5 * wh[0] * K[0, 0] / z[0], 0.5 * wh[1] * K[1, 1] / z[0]
    return (p[0, 0] - hw, p[0, 1] - hh, p[0, 0] + hw, p[0, 1] + hh)


def _inside(b):
    return b[0] > 3 and b[1] > 3 and b[2] < W - 3 and b[3] < H - 3


def _survey(spec, seed=0):
    """Two streets of positioned landmarks (three keyframes each) and tentative ones (one or two
    keyframes); returns {landmark id: (X, wh)} of the tentative ones."""
    rng = np.random.default_rng(seed)
    views, lms, truth = [], [], []
    for x0 in STREETS:
        views += [View(int(1e9 * (x0 + 3 * k)) + 1, K, camera_pose(x0 + 3.0 * k, -1.5, 1.5,
                                                                   yaw=math.radians(math.sin(k))), SIZE, k)
                  for k in range(20)]
    for x0 in STREETS:
        keys = [v for v in views if x0 <= v.T[0, 3] < x0 + 100]
        for i in range(45):
            X = np.array([x0 + rng.uniform(12, 60), rng.choice([-1, 1]) * rng.uniform(3, 8), rng.uniform(0.4, 2.0)])
            wh = (rng.uniform(0.4, 1.2), rng.uniform(0.6, 1.8))
            k0 = int((X[0] - x0 - rng.uniform(8, 16)) // 3)
            seen = keys[k0:k0 + (3 if i % 3 == 0 else 1 + i % 2)]
            obs = [Observation("map", v.stamp_ns, _box(X, wh, v.T), CATS[i % 3]) for v in seen]
            obs = [o for o in obs if _inside(o.box)]
            if not obs:
                continue
            positioned = i % 3 == 0
            lm = Landmark(CATS[i % 3], X if positioned else None, np.array(wh), 0.05 if positioned else float("inf"),
                          views=len(obs), observations=obs)
            lms.append(lm)
            truth.append((lm, X, wh))
    write_survey(spec, "/survey", "survey-fp", [(v, "cam") for v in views], lms, {})
    return {lm.id: (X, wh) for lm, X, wh in truth if lm.X is None}


def _frames(tentative, n=30, seed=1):
    """A drive along the first street only: detections at most tentative objects, some clutter."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        T = camera_pose(4.0 + 1.5 * i, -1.2 + 0.4 * math.sin(i / 3), 1.5, yaw=math.radians(5 * math.sin(i / 4)))
        boxes, cats = [], []
        for lid, (X, wh) in tentative.items():
            b = _box(X, wh, T)
            if 1 < project(X[None], K, T)[1][0] < 80 and _inside(b) and rng.random() < 0.7:
                boxes.append(np.array(b) + rng.normal(0, 1, 4))
                cats.append(CATS[(lid - 1) % 3] if rng.random() < 0.9 else CATS[0])
        out.append(LiveFrame(View(10**12 + i, K, T, SIZE, i), np.array(boxes).reshape(-1, 4), cats,
                             np.ones(len(boxes)), None))
    return out


class _AllAtOnce:
    """The observer's query before the tentative index: every tentative landmark at the first frame."""

    def __init__(self, cache):
        self.cache = cache

    def __call__(self, lo, hi):
        return self.cache(lo, hi)

    def tentative(self):
        return self.cache.tentative()


def test_tentative_landmarks_read_near_the_path_give_the_evidence_of_reading_all(spec):  # noqa: F811
    tentative = _survey(spec)
    frames = _frames(tentative)
    with open_store(spec) as st:
        assert st.counts()["tentative_rtree"] == len(st.tentative_ids()) == len(tentative)
        near = Observer(MapConfig(), U.LandmarkCache(st))
        every = Observer(MapConfig(), _AllAtOnce(U.LandmarkCache(st)))
        for lf in frames:
            near.step(lf)
            every.step(lf)
        assert near.evidence == every.evidence and near.observations == every.observations
        kinds = {k for c in near.evidence.values() for k in ("same", "missed") if getattr(c, k)}
        assert kinds == {"same", "missed"}, near.evidence  # the rays gave evidence of both kinds
        read = {r.lm.id for r in near.rays}
        assert 0 < len(read) < len(every.rays)  # (a ray needs a size prior and a box off the border)
        assert all(tentative[i][0][0] < STREETS[1] for i in read)  # nothing of the far street
        # the node: tentative landmarks near the held keyframes (the first street's), as load_near
        views = [(f.view.K, f.view.T) for f in frames[::5]]
        reach = MapConfig().far_m + 10.0
        lms, kfs, prior = L.load_tentative(st, 10_000, views, reach, MapConfig().far_m)
        assert read <= {lm.id for lm in lms} and all(tentative[lm.id][0][0] < STREETS[1] for lm in lms)
        assert len(L.load_tentative(st, 10_000)[0]) == len(tentative)  # without views: all of them
        with pytest.raises(ValueError, match="more than map_max_landmarks 3"):
            L.load_tentative(st, 3, views, reach, MapConfig().far_m)
        # far_m beyond the indexed ray depth: the index cannot say, every tentative landmark is read
        far = MapConfig()
        far.far_m = 500.0
        wide = Observer(far, U.LandmarkCache(st))
        wide.step(frames[0])
        assert len(wide.rays) == len(every.rays)
        assert len(L.load_tentative(st, 10_000, views, reach, far.far_m)[0]) == len(tentative)


#: what schema 4 added (``to_version`` drops it for an older store)
UNDO_4 = ("ALTER TABLE landmarks DROP COLUMN decision", "ALTER TABLE events DROP COLUMN reason")
#: what schema 5 added (the association point's columns, the change-score columns)
UNDO_5 = tuple(f"ALTER TABLE landmarks DROP COLUMN assoc_{c}" for c in "xyz") + (
    "ALTER TABLE evidence DROP COLUMN scored", "ALTER TABLE evidence DROP COLUMN logodds",
    "ALTER TABLE landmarks DROP COLUMN n_scored", "ALTER TABLE landmarks DROP COLUMN logodds")


def to_version(st, version, *statements):
    """The store as an older schema ``version`` wrote it: ``statements`` undo the later migrations, then
    the version is set (``meta`` on PostgreSQL, ``PRAGMA user_version`` on SQLite)."""
    with st.transaction() as con:
        for q in statements:
            con.execute(q)
        if st.path.startswith("postgresql"):
            con.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(version),))
    if not st.path.startswith("postgresql"):
        st.con.execute(f"PRAGMA user_version = {int(version)}")


def _downgrade(st):
    """The store as schema version 2 wrote it: no tentative index, no (landmark, source, id) index, no
    decision / reason columns (schema 4), no association point and no change-score columns (schema 5)."""
    to_version(st, 2, *UNDO_5, *UNDO_4, "DROP TABLE tentative_rtree", "DROP INDEX observations_landmark_source",
               "DELETE FROM meta WHERE key = 'tentative_ray_depth_m'")


def test_a_version_2_store_migrates_and_indexes_its_tentative_landmarks(spec):  # noqa: F811
    tentative = _survey(spec)
    with open_store(spec) as st:
        built = st.con.execute(RAY_BOXES).fetchall()
        _downgrade(st)
    with open_store(spec) as st:  # opening migrates
        if spec.startswith("postgresql"):
            assert dict(st.con.execute("SELECT key, value FROM meta").fetchall())["schema_version"] == "5"
        else:
            assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 5
        assert st.tentative_depth() == 200.0
        got = st.con.execute(RAY_BOXES).fetchall()
        assert [r[0] for r in got] == [r[0] for r in built] == sorted(tentative)
        assert np.allclose(np.array(got)[:, 1:], np.array(built)[:, 1:])
        lo, hi = search_box(K, camera_pose(10.0, -1.5, 1.5), SIZE, MapConfig())
        assert 0 < len(st.tentative_ids_in_box(lo, hi)) < len(tentative)


def test_a_landmark_with_a_million_survey_observations_is_read_capped(spec):  # noqa: F811
    _survey(spec)
    n = 200_000 if spec.startswith("postgresql") else 1_000_000  # (PostgreSQL writes them slowly: same path)
    with open_store(spec) as st:
        lid, tid = st.con.execute("SELECT MIN(id) FROM landmarks WHERE x IS NOT NULL").fetchone()[0], \
            st.tentative_ids()[0]
        before = {lm.id: len(lm.observations) for lm in st.landmarks(with_survey_obs=True)}
        with st.transaction() as con:  # the hostile rows, written by the database itself
            for target in (lid, tid):
                con.execute("WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < ?) "
                            "INSERT INTO observations(landmark_id, drive_id, source, stamp_ns, x1, y1, x2, y2, "
                            "category, score, kind) SELECT ?, 1, 'map', 7, 1.0, 2.0, 30.0, 40.0, 'bollard', 0.5, "
                            "'survey' FROM n", (n, target))
        said = []
        st.warn = said.append
        lms = {lm.id: lm for lm in st.landmarks(with_survey_obs=True)}
        assert len(lms[lid].observations) == len(lms[tid].observations) == MAX_SURVEY_OBS
        assert lms[lid].observations[:before[lid]] == lms[lid].observations[:before[lid]]
        assert all(len(lm.observations) == before[i] for i, lm in lms.items() if i not in (lid, tid))
        assert st.survey_obs_capped == 2 and len(said) == 1 and f"more than {MAX_SURVEY_OBS}" in said[0]
        # the node's loads are capped the same way
        X = lms[lid].X
        near = L.load_near(st, [(K, camera_pose(X[0] - 10, -1.5, 1.5))], 30.0, 10_000)
        assert len(next(lm for lm in near if lm.id == lid).observations) == MAX_SURVEY_OBS
        tent = L.load_tentative(st, 10_000)[0]
        assert len(next(lm for lm in tent if lm.id == tid).observations) == MAX_SURVEY_OBS
        assert st.survey_obs_capped == 4 and len(said) == 3


def test_visible_query_with_the_bounds_cull_is_the_full_scan(spec):  # noqa: F811
    rng = np.random.default_rng(5)
    lms = []
    for i in range(400):
        X = np.array([rng.uniform(0, 200), rng.uniform(-12, 12), rng.uniform(0, 4)])
        lms.append(Landmark(CATS[i % 3], X, np.array([rng.uniform(0.05, 3), rng.uniform(0.05, 3)]), 0.1,
                            views=2, observations=[Observation("map", 1, (1.0, 1, 5, 5), CATS[i % 3])]))
    write_survey(spec, "/survey", "fp", [(View(1, K, camera_pose(0, 0, 1.5), SIZE, 0), "cam")], lms, {})
    cfg = MapConfig()
    with open_store(spec) as st:
        rows = np.array(st.con.execute("SELECT id, assoc_x, assoc_y, assoc_z, width_m, height_m FROM landmarks"
                                       ).fetchall())  # the association point: what visibility projects
        seen = 0
        for k in range(40):
            T = camera_pose(rng.uniform(-20, 180), rng.uniform(-8, 8), rng.uniform(0.5, 3),
                            yaw=math.radians(rng.uniform(-180, 180)))
            full = visibility(rows[:, 1:4], rows[:, 4:6], K, T, SIZE, cfg)
            ids, _vis = visible_ids(st, View(0, K, T, SIZE), cfg)
            assert sorted(ids.tolist()) == sorted(rows[full.visible, 0].astype(int).tolist())
            seen += len(ids)
        assert seen > 100


def test_map_params_file_sets_thresholds_and_refuses_bad_ones(tmp_path):
    from objcd_ros.mapping.map_params import load_map_params
    from objcd_ros.pipeline.params import validate

    good = tmp_path / "map.yaml"
    good.write_text("track_gate: 0.5\nmap_assoc_gate: 1.5\nmin_visible: 4\n")
    cfg = load_map_params(str(good))
    assert (cfg.track_gate, cfg.assoc_gate, cfg.min_visible) == (0.5, 1.5, 4)
    assert cfg.far_m == MapConfig().far_m and validate("map_params", str(good)) is None
    for text, why in (("nope: 1\n", "unknown map threshold 'nope'"), ("min_visible: 2.5\n", "expected int"),
                      ("track_gate: -1\n", "outside"), ("- 1\n", "must be a mapping"), ("a: [\n", "not YAML"),
                      ("track_gate: {a: 1}\n", "needs a number")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(ValueError, match=why):
            load_map_params(str(bad))
        assert validate("map_params", str(bad)).startswith(f"map_params: {bad}")
    assert "cannot read" in validate("map_params", str(tmp_path / "missing.yaml"))


def test_map_update_settings_read_map_params_then_set(tmp_path):
    import argparse

    from objcd_ros.mapping.commands import _settings

    (tmp_path / "map.yaml").write_text("track_gate: 0.5\nassoc_gate: 1.5\n")
    (tmp_path / "node.yaml").write_text("change_node:\n  ros__parameters:\n    map_params: %s\n"
                                        % (tmp_path / "map.yaml"))
    args = argparse.Namespace(params=str(tmp_path / "node.yaml"), set=["assoc_gate=2.0", "gamma=0.3"],
                              detections_topic="")
    values, cfg = _settings(args)
    assert (cfg.track_gate, cfg.assoc_gate) == (0.5, 2.0) and values["gamma"] == 0.3
