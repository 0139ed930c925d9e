"""The map store's contract, run on both backends: SQLite (a file) and PostgreSQL (a real server the
fixture starts, a fresh database per test). Schema and version, foreign / newer / missing stores as
one-line errors, the spatial query against a full scan, idempotent drives, two concurrent writer
processes that both land, a killed writer that leaves the store as it was, and the same content and
export on both backends for the same writes (also through `objcd map build` / `update`)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping import update as U
from objcd_ros.mapping.build import write_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Counts, Landmark, Observation
from objcd_ros.mapping.export import iter_records
from objcd_ros.mapping.observe import Observer
from objcd_ros.mapping.schema import SCHEMA_VERSION
from objcd_ros.mapping.store import open_store, store_exists
from objcd_ros.mapping.tracks import View
from objcd_ros.mapping.visibility import frustum_aabb

from pg_server import pg_server  # noqa: F401  (the session's PostgreSQL server)
from test_mapping_store import WRITER

K = intrinsics(640, 360, 90.0)
SIZE = (360, 640)
TABLE_COLS = {  # content compared within and across backends (created_utc is wall-clock time)
    "drives": "id, kind, bag, fingerprint, first_stamp_ns, last_stamp_ns, frames, used_frames, stats",
    "keyframes": "drive_id, stamp_ns, frame_id, width, height, K, T_map_cam",
    "landmarks": "*",
    "observations": "*",
    "evidence": "*",
    "events": "id, landmark_id, drive_id, old_status, new_status, confidence, first_stamp_ns, last_stamp_ns",
    "survey_encodings": "drive_id, model_key, stamp_ns, digest, meta, data",
}


@pytest.fixture(params=["sqlite", "postgresql"])
def spec(request, tmp_path):
    """Where a new store goes: a file path, or the URL of a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return str(tmp_path / "MAP.db")
    return request.getfixturevalue("pg_server").fresh_db()


def _survey(spec: str, n: int = 12) -> None:
    """A store with n landmarks along a street (one tentative) and 5 keyframes."""
    views = [(View(10**9 * k, K, camera_pose(3.0 * k, -1.5, 1.5), SIZE, k), "cam") for k in range(5)]
    lms = []
    for i in range(n):
        X = None if i == n - 1 else np.array([10.0 + 3 * i, 4.0 * (-1) ** i, 1.0 + 0.1 * (i % 3)])
        lm = Landmark("trash_bin" if i % 2 else "traffic_sign", X, np.array([0.8, 1.0]), 0.1,
                      np.linspace(0.1, 0.9, 4), views=2)
        lm.observations = [Observation("map", 10**9 * k, (100.0 + i, 100, 140 + i, 150.25), lm.category, 0.75)
                           for k in (0, 1)]
        lms.append(lm)
    write_survey(spec, "/survey_bag", "survey-fp", views, lms, {"test": True})


def _content(spec: str, rtree: bool = True) -> dict:
    """Every table's rows (by id), as plain Python values; the R*Tree's bounds only within a backend."""
    out = {}
    with open_store(spec) as st:
        for t, cols in TABLE_COLS.items():
            rows = st.con.execute(f"SELECT {cols} FROM {t} ORDER BY 1, 2").fetchall()
            out[t] = [tuple(bytes(v) if isinstance(v, memoryview) else v for v in r) for r in rows]
        if rtree:
            out["landmark_rtree"] = st.con.execute("SELECT id, min_x, max_x, min_y, max_y, min_z, max_z "
                                                   "FROM landmark_rtree ORDER BY id").fetchall()
            out["tentative_rtree"] = st.con.execute("SELECT id, min_x, max_x, min_y, max_y, min_z, max_z "
                                                    "FROM tentative_rtree ORDER BY id").fetchall()
    return out


def _writer(spec: str, fp: str, hold: float = 0.0) -> subprocess.Popen:
    """A drive written by the real update code path in a child process (test_mapping_store's script)."""
    return subprocess.Popen([sys.executable, "-c", WRITER, spec, fp, str(hold)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _drive_observer(ids) -> Observer:
    obs = Observer(MapConfig(), lambda lo, hi: [])
    for k, lid in enumerate(ids):
        obs.evidence[lid] = Counts(same=k % 3, changed=int(k == 2) * 4, missed=(k + 1) % 4)
        obs.stamps[lid] = (100 + k, 200 + k)
        obs.observations[lid] = [Observation("drive", 100 + k + j, (1.5 + j, 2, 30, 40.125), "trash_bin", 0.5,
                                             "same", match_p=0.25 if j else None) for j in range(3)]
    return obs


def test_schema_version_survey_and_counts(spec):
    assert not store_exists(spec)
    _survey(spec)
    assert store_exists(spec)
    with open_store(spec) as st:
        c = st.counts()
        assert c["landmarks"] == 12 and c["landmark_rtree"] == 11 and c["keyframes"] == 5
        assert c["tentative_rtree"] == 1 and st.tentative_depth() == 200.0
        assert c["events"] == 12 and c["observations"] == 24 and c["drives"] == 1
        assert st.survey() == (1, "/survey_bag")
        lms = st.landmarks(with_survey_obs=True)
        assert [lm.id for lm in lms] == list(range(1, 13))
        assert sum(lm.tentative for lm in lms) == 1 and all(len(lm.observations) == 2 for lm in lms)
        assert np.allclose(lms[0].emb, np.linspace(0.1, 0.9, 4), atol=1e-7)
        kf = st.keyframes()
        assert len(kf) == 5 and kf[1][2] == SIZE and np.allclose(kf[1][3], K)
        if spec.startswith("postgresql"):
            meta = dict(st.con.execute("SELECT key, value FROM meta").fetchall())
            assert meta == {"application": "objcd map", "schema_version": str(SCHEMA_VERSION),
                            "tentative_ray_depth_m": "200"}
        else:
            assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    with pytest.raises(ValueError, match="exists already|holds a map already"):
        write_survey(spec, "/other", "fp2", [], [], {})
    assert _content(spec)["drives"][0][3] == "survey-fp"  # the refused build touched nothing


def test_spatial_query_matches_a_full_scan(spec):
    _survey(spec, 40)
    with open_store(spec) as st:
        every = [lm for lm in st.landmarks() if lm.X is not None]
        for x in (0.0, 20.0, 60.0):
            lo, hi = frustum_aabb(K, camera_pose(x, -1.5, 1.5), SIZE, 30.0)
            got = st.ids_in_box(lo, hi)
            scan = sorted(lm.id for lm in every if np.all(lm.X + 0.5 >= lo) and np.all(lm.X - 0.5 <= hi))
            assert got == scan and 0 < len(got) < len(every)
            ids, pos, sizes = st.positions_in_box(lo, hi)
            assert ids.tolist() == scan and pos.shape == (len(scan), 3) and np.allclose(sizes, [0.8, 1.0])


def test_drive_idempotent_and_two_concurrent_writer_processes_both_land(spec):
    _survey(spec)
    a = _writer(spec, "drive-a", hold=3.0)  # holds the write lock for 3 s inside its transaction
    assert a.stdout.readline().strip() == "in-transaction"
    b = _writer(spec, "drive-b")  # waits for it (busy timeout / lock_timeout), then lands
    out_a, err_a = a.communicate(timeout=120)
    out_b, err_b = b.communicate(timeout=120)
    assert a.returncode == 0 and b.returncode == 0, err_a + err_b
    assert "written" in out_a and "written" in out_b
    with open_store(spec) as st:
        assert st.counts()["drives"] == 3 and st.drive_id("drive-a") == 2 and st.drive_id("drive-b") == 3
        for lm in st.landmarks([1, 2, 3, 4, 5]):
            assert lm.counts == Counts(same=2, missed=8) and lm.status == "DISAPPEARED"
        assert st.con.execute("SELECT COUNT(*) FROM events WHERE new_status = 'DISAPPEARED'").fetchone()[0] == 5
    before = _content(spec)
    again = _writer(spec, "drive-a")  # the same drive again: nothing changes
    out, err = again.communicate(timeout=120)
    assert again.returncode == 0 and "already in the map" in out, err
    assert _content(spec) == before


def test_killed_writer_leaves_the_store_as_it_was(spec):
    _survey(spec)
    before = _content(spec)
    p = _writer(spec, "drive-k", hold=30.0)
    assert p.stdout.readline().strip() == "in-transaction"  # rows written, not committed
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    assert _content(spec) == before
    ok = _writer(spec, "drive-k")  # the store takes the drive afterwards, numbered as if nothing happened
    out, err = ok.communicate(timeout=120)
    assert ok.returncode == 0 and "written" in out, err
    with open_store(spec) as st:
        assert st.drive_id("drive-k") == 2


def test_error_inside_a_drive_rolls_it_back(spec):
    _survey(spec)
    before = _content(spec)
    obs = _drive_observer([1, 2, 999])  # landmark 999 does not exist: a foreign-key error mid-drive
    with pytest.raises(ValueError, match="rolled back|no landmark|FOREIGN KEY|foreign key|index"):
        U.write_drive(open_store(spec), "/d", "drive-x", obs, [], MapConfig(), U.DriveSummary(bag="/d"), [5])
    assert _content(spec) == before


def test_same_writes_same_content_and_export_on_both_backends(tmp_path, pg_server):
    specs = [str(tmp_path / "MAP.db"), pg_server.fresh_db()]
    for s in specs:
        new = Landmark("bench", np.array([31.0, 5.0, 0.5]), np.array([1.5, 0.5]), 0.2, np.ones(4) / 2,
                       origin="drive", views=3, survey_views=2)
        new.observations = [Observation("drive", 150 + j, (10.0, 20, 30, 40), "bench", 0.9, "appeared")
                            for j in range(3)]
        new.counts = Counts(appeared=3)
        _survey(s, 20)
        for d, ids in (("drive-1", [1, 3, 5, 7]), ("drive-2", [2, 3, 5, 11])):
            store = open_store(s)
            U.write_drive(store, "/" + d, d, _drive_observer(ids), [new] if d == "drive-2" else [], MapConfig(),
                          U.DriveSummary(bag=d), [100, 300])
            store.close()
    a, b = (_content(s, rtree=False) for s in specs)
    for t in TABLE_COLS:
        assert a[t] == b[t], t
    ra, rb = (list(iter_records(s)) for s in specs)
    assert ra == rb and len(ra) == 21 and json.dumps(ra) == json.dumps(rb)
    with open_store(specs[0]) as s0, open_store(specs[1]) as s1:
        for x in np.linspace(0, 60, 7):
            lo, hi = frustum_aabb(K, camera_pose(float(x), -1.5, 1.5), SIZE, 25.0)
            assert s0.ids_in_box(lo, hi) == s1.ids_in_box(lo, hi)


def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "objcd_ros.cli", *argv], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_postgres_foreign_newer_missing_and_unreachable_are_one_line_errors(pg_server):
    import psycopg

    foreign = pg_server.fresh_db()
    with psycopg.connect(foreign, autocommit=True) as con:
        con.execute("CREATE TABLE cities(name TEXT)")
    newer = pg_server.fresh_db()
    _survey(newer)
    with psycopg.connect(newer, autocommit=True) as con:
        con.execute("UPDATE meta SET value = %s WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),))
    partial = pg_server.fresh_db()  # a development build's schema 5 with only some of its columns
    _survey(partial)
    with psycopg.connect(partial, autocommit=True) as con:
        con.execute("ALTER TABLE landmarks DROP COLUMN assoc_x")
    empty = pg_server.fresh_db()
    dead = "postgresql://objcd:secret@127.0.0.1:1/none"
    cases = [(foreign, "not an objcd map store"), (newer, "newer"), (empty, "no objcd map store"),
             (dead, "cannot connect"), (partial, "without columns landmarks.assoc_x")]
    for url, why in cases:
        with pytest.raises(ValueError, match=why):
            open_store(url)
        r = _cli("map", "show", url)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and why in r.stderr
        assert "secret" not in r.stderr
    with psycopg.connect(empty) as con:  # a refused open created nothing
        assert con.execute("SELECT COUNT(*) FROM information_schema.tables WHERE table_schema = 'public'"
                           ).fetchone()[0] == 0


def test_objcd_map_build_and_update_give_the_same_export_on_both_backends(tmp_path, pg_server):
    """The real commands (the shipped model, external ground-truth boxes) on a small street: a SQLite
    file and a PostgreSQL URL end with the same export; the same drive again changes neither."""
    from objcd_ros.data.synth_bag import BagConfig, write_demo_bags

    street = tmp_path / "street"
    write_demo_bags(street, BagConfig(width=384, height=192, live_frames=8, seed=5, detections=True))
    ext_map = ["--set", "detection_source=external", "--detections-topic", "/map/camera/detections"]
    ext_drive = ["--set", "detection_source=external", "--detections-topic", "/camera/detections"]
    exports = []
    for spec in (str(tmp_path / "MAP.db"), pg_server.fresh_db()):
        r = _cli("map", "build", str(street / "map"), "-o", spec, *ext_map, "--no-progress")
        assert r.returncode == 0, r.stderr
        r = _cli("map", "build", str(street / "map"), "-o", spec, *ext_map, "--no-progress")
        assert r.returncode == 1 and "exists already" in r.stderr  # a built map is never overwritten
        r = _cli("map", "update", spec, str(street / "drive"), *ext_drive, "--no-progress")
        assert r.returncode == 0 and "written" in r.stdout, r.stderr
        before = _content(spec, rtree=False)
        r = _cli("map", "update", spec, str(street / "drive"), *ext_drive, "--no-progress")
        assert r.returncode == 0 and "already in the map" in r.stdout, r.stderr
        assert _content(spec, rtree=False) == before
        r = _cli("map", "export", spec, "--format", "jsonl")
        assert r.returncode == 0, r.stderr
        exports.append([json.loads(x) for x in r.stdout.splitlines()])
        r = _cli("map", "show", spec)
        assert r.returncode == 0 and "landmarks" in r.stdout, r.stderr
    assert exports[0] == exports[1] and len(exports[0]) > 0
    assert any(o["source"] == "drive" for rec in exports[0] for o in rec["observations"])
