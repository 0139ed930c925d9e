"""MAP.db: schema and migrations, foreign / corrupt / newer files, R*Tree queries, the export schema,
and drive writes that are atomic (killed mid-transaction, full disk), idempotent and concurrent
(two real processes on one store)."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping.build import write_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Counts, Landmark, Observation
from objcd_ros.mapping.export import iter_records, write_csv, write_geojson
from objcd_ros.mapping.schema import SCHEMA_VERSION
from objcd_ros.mapping.store import MapStore
from objcd_ros.mapping.tracks import View
from objcd_ros.mapping.visibility import frustum_aabb, visibility

K = intrinsics(640, 360, 90.0)
SIZE = (360, 640)


def _survey(db: Path, n: int = 12) -> None:
    """A store with n landmarks along a street (one tentative) and 5 keyframes."""
    views = [(View(10**9 * k, K, camera_pose(3.0 * k, -1.5, 1.5), SIZE, k), "cam") for k in range(5)]
    lms = []
    for i in range(n):
        X = None if i == n - 1 else np.array([10.0 + 3 * i, 4.0 * (-1) ** i, 1.0])
        lm = Landmark("trash_bin" if i % 2 else "traffic_sign", X, np.array([0.8, 1.0]), 0.1,
                      np.ones(4) / 2, views=2)
        lm.observations = [Observation("map", 10**9 * k, (100.0 + i, 100, 140 + i, 150), lm.category) for k in (0, 1)]
        lms.append(lm)
    write_survey(str(db), str(db.parent / "survey_bag"), "survey-fp", views, lms, {"test": True})


def _digest(db: Path) -> str:
    """Content of every table (not the file bytes: WAL checkpoints move pages)."""
    con = sqlite3.connect(db)
    h = hashlib.sha256()
    for t in ("drives", "keyframes", "landmarks", "observations", "evidence", "events", "landmark_rtree"):
        for row in con.execute(f"SELECT * FROM {t} ORDER BY 1"):
            h.update(repr(row).encode())
    con.close()
    return h.hexdigest()


# A drive written by the real update code path (update.write_drive) in a child process
WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from objcd_ros.mapping import update as U
    from objcd_ros.mapping.config import MapConfig
    from objcd_ros.mapping.evidence import Counts, Observation
    from objcd_ros.mapping.observe import Observer
    from objcd_ros.mapping.store import open_store
    db, fp, hold = sys.argv[1], sys.argv[2], float(sys.argv[3])
    store = open_store(db)
    obs = Observer(MapConfig(), lambda lo, hi: [])
    for lid in range(1, 6):
        obs.evidence[lid] = Counts(same=1, missed=4)
        obs.stamps[lid] = (5, 9)
        obs.observations[lid] = [Observation("drive", 5, (1.0, 2.0, 30.0, 40.0), "traffic_sign", 1.0, "same")]
    if hold:
        real = store.add_observations
        def slow(*a, **k):
            real(*a, **k)
            print("in-transaction", flush=True)
            time.sleep(hold)
        store.add_observations = slow
    summ = U.DriveSummary(bag=fp)
    U.write_drive(store, "/nonexistent/" + fp, fp, obs, [], MapConfig(), summ, [5, 9])
    print(summ.outcome, flush=True)
""")


def _writer(db: Path, fp: str, hold: float = 0.0) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", WRITER, str(db), fp, str(hold)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_new_store_schema_wal_and_survey(tmp_path):
    db = tmp_path / "MAP.db"
    _survey(db)
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    con.close()
    with MapStore(str(db)) as st:
        c = st.counts()
        assert c["landmarks"] == 12 and c["landmark_rtree"] == 11 and c["keyframes"] == 5
        assert c["events"] == 12 and c["observations"] == 24 and c["drives"] == 1
        assert st.survey()[1].endswith("survey_bag")
        lms = st.landmarks(with_survey_obs=True)
        assert sum(lm.tentative for lm in lms) == 1 and all(len(lm.observations) == 2 for lm in lms)
        assert lms[0].emb is not None and lms[0].emb.shape == (4,)


def test_rtree_query_matches_a_full_scan(tmp_path):
    db = tmp_path / "MAP.db"
    _survey(db, 40)
    T = camera_pose(20.0, -1.5, 1.5)
    with MapStore(str(db)) as st:
        lo, hi = frustum_aabb(K, T, SIZE, 30.0)
        got = set(st.ids_in_box(lo, hi))
        every = [lm for lm in st.landmarks() if lm.X is not None]
        scan = {lm.id for lm in every if np.all(lm.X + 0.5 >= lo) and np.all(lm.X - 0.5 <= hi)}
        assert got == scan and 0 < len(got) < len(every)
        # every landmark the camera can see is among the R*Tree's
        X = np.array([lm.X for lm in every])
        vis = visibility(X, np.array([lm.size_m for lm in every]), K, T, SIZE, MapConfig(far_m=30.0))
        assert {lm.id for lm, v in zip(every, vis.visible) if v} <= got


def test_foreign_corrupt_newer_and_missing_stores_are_one_line_errors(tmp_path):
    foreign = tmp_path / "foreign.db"
    con = sqlite3.connect(foreign)
    con.execute("CREATE TABLE cities(name TEXT)")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="not an objcd map store"):
        MapStore(str(foreign))
    corrupt = tmp_path / "corrupt.db"
    corrupt.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(ValueError, match="not a usable map store"):
        MapStore(str(corrupt))
    newer = tmp_path / "newer.db"
    _survey(newer)
    con = sqlite3.connect(newer)
    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="newer"):
        MapStore(str(newer))
    with pytest.raises(FileNotFoundError):
        MapStore(str(tmp_path / "nothing.db"))
    partial = tmp_path / "partial.db"  # a development build's schema 5 with only some of its columns
    _survey(partial)
    con = sqlite3.connect(partial)
    con.execute("ALTER TABLE landmarks DROP COLUMN n_scored")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="without columns landmarks.n_scored"):
        MapStore(str(partial))
    for path in (foreign, corrupt, newer, partial):
        r = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "map", "show", str(path)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 1 and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and str(path) in r.stderr


def test_export_schema_jsonl_geojson_csv(tmp_path):
    db = tmp_path / "MAP.db"
    _survey(db)
    recs = list(iter_records(str(db)))
    assert len(recs) == 12
    for r in recs:
        assert isinstance(r["id"], str) and r["status"] in ("UNCHANGED", "CHANGED", "APPEARED", "DISAPPEARED",
                                                            "UNOBSERVED")
        assert 0.0 <= r["confidence"] <= 1.0 and isinstance(r["category"], str)
        assert r["position"] is None or (len(r["position"]) == 3 and all(isinstance(v, float) for v in r["position"]))
        assert set(r["evidence"]) == {"same", "changed", "missed", "appeared", "scored", "logodds"}
        for o in r["observations"]:
            assert o["source"] in ("map", "drive") and isinstance(o["stamp_ns"], int) and o["change_p"] is None
            assert len(o["box"]) == 4 and isinstance(o["category"], str)
    assert sum(r["position"] is None for r in recs) == 1 and all(r["tentative"] == (r["position"] is None)
                                                                  for r in recs)
    json.dumps(recs)  # plain JSON types only
    r = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "map", "export", str(db), "--format", "jsonl"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and [json.loads(x) for x in r.stdout.splitlines()] == recs
    out = tmp_path / "g.geojson"
    with open(out, "w") as fh:
        write_geojson(str(db), fh)
    g = json.loads(out.read_text())
    assert g["type"] == "FeatureCollection" and len(g["features"]) == 12 and "local" in g["crs_note"]
    pts = [f for f in g["features"] if f["geometry"]]
    assert len(pts) == 11 and all(len(f["geometry"]["coordinates"]) == 2 and "z" in f["properties"] for f in pts)
    csv_path = tmp_path / "m.csv"
    with open(csv_path, "w") as fh:
        write_csv(str(db), fh)
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("id,category,status") and len(lines) == 13


def test_drive_write_idempotent_and_two_concurrent_processes_both_land(tmp_path):
    db = tmp_path / "MAP.db"
    _survey(db)
    # one process holds the write lock for 3 s inside its transaction; the other waits (busy timeout)
    a = _writer(db, "drive-a", hold=3.0)
    assert a.stdout.readline().strip() == "in-transaction"
    b = _writer(db, "drive-b")
    out_a, err_a = a.communicate(timeout=120)
    out_b, err_b = b.communicate(timeout=120)
    assert a.returncode == 0 and b.returncode == 0, err_a + err_b
    assert "written" in out_a and "written" in out_b
    with MapStore(str(db)) as st:
        assert st.counts()["drives"] == 3
        for lm in st.landmarks([1, 2, 3, 4, 5]):
            assert lm.counts == Counts(same=2, missed=8)  # evidence of both drives
            assert lm.status == "DISAPPEARED"
        ev = st.con.execute("SELECT COUNT(*) FROM events WHERE new_status = 'DISAPPEARED'").fetchone()[0]
        assert ev == 5  # one status change each, by the drive that made it
    before = _digest(db)
    again = _writer(db, "drive-a")  # the same drive again: nothing changes
    out, err = again.communicate(timeout=120)
    assert again.returncode == 0 and "already in the map" in out, err
    assert _digest(db) == before


def test_killed_update_leaves_the_store_as_it_was(tmp_path):
    db = tmp_path / "MAP.db"
    _survey(db)
    before = _digest(db)
    p = _writer(db, "drive-k", hold=30.0)
    assert p.stdout.readline().strip() == "in-transaction"  # rows of this drive are written, not committed
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    assert _digest(db) == before
    with MapStore(str(db)) as st:
        assert st.drive_id("drive-k") is None
    # and the store still takes the drive afterwards
    ok = _writer(db, "drive-k")
    out, err = ok.communicate(timeout=120)
    assert ok.returncode == 0 and "written" in out, err


def test_full_disk_rolls_back(tmp_path):
    from objcd_ros.mapping import update as U
    from objcd_ros.mapping.observe import Observer

    db = tmp_path / "MAP.db"
    _survey(db)
    before = _digest(db)
    st = MapStore(str(db))
    pages = st.con.execute("PRAGMA page_count").fetchone()[0]
    st.con.execute(f"PRAGMA max_page_count = {pages + 1}")  # SQLite's own "disk full" (SQLITE_FULL)
    obs = Observer(MapConfig(), lambda lo, hi: [])
    for lid in range(1, 12):
        obs.evidence[lid] = Counts(same=3)
        obs.observations[lid] = [Observation("drive", 5 + i, (1.0, 2, 3, 4), "x", 1.0, "same" + "-" * 3000)
                                 for i in range(20)]
    with pytest.raises(ValueError, match="full.*rolled back"):
        U.write_drive(st, "/d", "drive-full", obs, [], MapConfig(), U.DriveSummary(bag="/d"), [5])
    st.close()
    assert _digest(db) == before
