"""The live node's map session (objcd_ros.mapping.live, no rclpy) on a small synthetic street.

The survey map is built by the real ``objcd map build`` code path (``build_map``) from
``test_mapping_cli``'s street bags (external ground-truth boxes, the shipped model). The
same drive frames then go through ``objcd map update`` (``update_map``) on one copy of the
store and through a ``LiveSession`` (the node's per-frame session) on another: the
evidence per landmark, the statuses, and the store written in batches by ``write_batch``
(and by a ``MapWriter`` thread) must be those of the update.
"""
from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from objcd_ros.mapping import live as L
from objcd_ros.mapping import seams
from objcd_ros.mapping.build import build_map, load_survey_keyframes
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.store import open_store
from objcd_ros.mapping.update import DriveSummary, live_frame, read_drive, survey_values, update_map
from test_mapping_cli import street  # noqa: F401 - the module's synthetic street bags (fixture)
from pg_server import pg_server  # noqa: F401,E402 - the session's PostgreSQL server (fixture)

VALUES = {"detection_source": "external", "map_detections_topic": "/map/camera/detections", "threads": 1}
DRIVE_TOPIC = "/camera/detections"


def _values() -> dict:
    return seams.load_params(None, dict(VALUES))


@pytest.fixture(scope="module")
def survey(street):  # noqa: F811
    """(street folder, the survey store built by build_map, the update's store, parameter values)."""
    values = _values()
    db = street.parent / "live_survey.db"
    build_map(str(street / "map"), str(db), values, MapConfig(), log=lambda s: None)
    updated = street.parent / "live_updated.db"
    shutil.copy(db, updated)
    (summ,) = update_map(str(updated), [str(street / "drive")], values, MapConfig(), DRIVE_TOPIC, log=lambda s: None)
    assert summ.outcome == "written", summ.format()
    return street, db, updated, values


@pytest.fixture(scope="module")
def live_frames(survey):
    """The map's LiveFrame of every processed drive frame, computed once with a pipeline like the node's."""
    street, db, _updated, values = survey
    store = open_store(str(db))
    values = survey_values(values, store)
    store.close()
    pipe = seams.open_pipeline(values, None, lambda s: None)
    load_survey_keyframes(pipe, str(street / "map"), values)
    out = [live_frame(fr, res, lv, pipe)
           for _ns, fr, res, lv in read_drive(pipe, str(street / "drive"), values, DRIVE_TOPIC, DriveSummary("d"))]
    views = [(kf.frame.K, kf.frame.pose) for kf in pipe.store.keyframes()]
    reach = MapConfig().far_m + float(values["keyframe_max_distance_m"])
    yield out, views, reach
    pipe.close()


def _session(db: Path, views, reach) -> L.LiveSession:
    store = open_store(str(db))
    try:
        lms = L.load_near(store, views, reach, 100_000)
        tentative = L.load_tentative(store, 100_000)
    finally:
        store.close()
    return L.LiveSession(lms, MapConfig(), L.new_drive_id("/test/change_node"), tentative)


def _drive_rows(db: Path, kind_bag: str = "") -> dict:
    """landmark id -> (same, changed, missed, appeared) of the one non-survey drive of the store."""
    con = sqlite3.connect(db)
    rows = con.execute("SELECT e.landmark_id, e.same, e.changed, e.missed, e.appeared FROM evidence e JOIN drives d"
                       " ON d.id = e.drive_id WHERE d.kind = 'drive'").fetchall()
    con.close()
    return {r[0]: tuple(r[1:]) for r in rows}


def _statuses(db: Path) -> dict:
    con = sqlite3.connect(db)
    out = {r[0]: (r[1], round(r[2], 4), r[3], r[4], r[5], r[6]) for r in con.execute(
        "SELECT id, status, confidence, n_same, n_changed, n_missed, n_appeared FROM landmarks")}
    con.close()
    return out


def test_session_evidence_and_statuses_are_the_updates(survey, live_frames):
    street, db, updated, _values_ = survey
    frames, views, reach = live_frames
    assert len(frames) >= 5
    sess = _session(db, views, reach)
    assert len(sess.held) > 0
    seen = {}
    visible = associated = 0
    for lf in frames:
        fm = sess.step(lf)
        visible += fm.stats.visible
        associated += fm.stats.associated
        assert fm.held == len(sess.held)
        for st in fm.landmarks:
            assert st.frame_kind in L.FRAME_KINDS
            assert (st.live_index >= 0) == (st.frame_kind != "missed")
            assert -1 <= st.live_index < len(lf.boxes)
            seen[st.landmark.id] = st
    assert associated > 0 and visible >= associated
    # the update's evidence rows of the drive, less what its end-of-drive candidates added (changed
    # evidence for survey landmarks where another category was found), are the session's
    rows = _drive_rows(updated)
    cand = json.loads(sqlite3.connect(updated).execute(
        "SELECT stats FROM drives WHERE kind = 'drive'").fetchone()[0])["candidates"]
    replaced = cand.get("another category at a survey landmark: changed evidence", 0)
    # and less the ray views the end of the drive gave back (update.settle_rays: same -> missed or nothing)
    given_back = cand.get("a ray's views of another object: given back", 0)
    session = {lid: (c.same, c.changed, c.missed, c.appeared) for lid, c in sess.session.items()}
    back = 0
    for lid, (s, c, m, a) in rows.items():
        if lid not in sess.by_id:  # a drive-born landmark (candidates)
            continue
        got = session.get(lid, (0, 0, 0, 0))
        if (got[0], got[2]) != (s, m):
            assert got[0] > s and 0 <= m - got[2] <= got[0] - s, lid
            back += got[0] - s
        assert got[1] <= c
    assert back <= given_back
    assert sum(1 for lid in rows if lid in sess.by_id) == len(session)
    # tentative survey landmarks get their ray evidence in the session as in the update
    assert {lm.id for lm in sess.held.tentative()[0]} & set(session)
    assert sum(rows[lid][1] != session[lid][1] for lid in session) <= replaced
    # statuses: the last state the session published per landmark is the update's decision
    st = _statuses(updated)
    same = [lid for lid in seen if rows[lid][1] == session[lid][1] and rows[lid][0] == session[lid][0]]
    assert same
    for lid in same:
        assert (seen[lid].status, round(seen[lid].confidence, 4)) == st[lid][:2], lid
        assert (seen[lid].totals.same, seen[lid].totals.missed) == (st[lid][2], st[lid][4])


def test_batches_written_by_the_writer_thread_equal_the_update(survey, live_frames, tmp_path):
    street, db, updated, _v = survey
    frames, views, reach = live_frames
    live_db = tmp_path / "live.db"
    shutil.copy(db, live_db)
    sess = _session(live_db, views, reach)
    logs = []
    w = L.MapWriter(str(live_db), sess.drive_id, MapConfig(), max_batches=2, log=lambda lv, t: logs.append((lv, t)))
    for k, lf in enumerate(frames):
        sess.step(lf)
        if (k + 1) % 3 == 0:
            assert w.put(sess.take_batch())
            w.flush()
    assert w.put(sess.take_batch(final=True))
    assert w.close(), logs
    assert w.failed == 0 and w.written >= 2, logs
    # the same evidence per landmark, statuses and landmarks (new objects included) as the update
    assert _drive_rows(live_db) == _drive_rows(updated)
    assert _statuses(live_db) == _statuses(updated)
    con = sqlite3.connect(live_db)
    (fp, frames_n, stats) = con.execute("SELECT fingerprint, frames, stats FROM drives WHERE kind = 'drive'").fetchone()
    assert fp == sess.drive_id and frames_n == len(frames) and json.loads(stats)["final"] is True
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n_obs = con.execute("SELECT COUNT(*) FROM observations WHERE source = 'drive'").fetchone()[0]
    con.close()
    con = sqlite3.connect(updated)
    assert n_obs == con.execute("SELECT COUNT(*) FROM observations WHERE source = 'drive'").fetchone()[0]
    con.close()
    # a batch already written (same number) is not applied twice
    store = open_store(str(live_db))
    again = L.Batch(1, [1], {next(iter(_drive_rows(live_db))): L.Counts(same=5)})
    assert "already in the store" in L.write_batch(store, sess.drive_id, again, MapConfig(), {})
    store.close()
    assert _drive_rows(live_db) == _drive_rows(updated)


def test_the_final_batch_knows_every_frame_a_landmark_was_seen_in(survey, live_frames):
    """The session hands its observations on batch by batch; the end-of-drive candidates still need
    every frame of the drive where each landmark had a detection (a landmark seen beside a candidate
    is another object: ``update.co_seen``), as ``objcd map update`` derives them from its one batch."""
    from objcd_ros.mapping.observe import Observer
    from objcd_ros.mapping.update import LandmarkCache, observe_frame

    street, db, _updated, _v = survey
    frames, views, reach = live_frames
    store = open_store(str(db))
    try:
        obs = Observer(MapConfig(), LandmarkCache(store), MapConfig().live_max_gap)
        summ = DriveSummary("d")
        for lf in frames:
            observe_frame(obs, lf, summ)
    finally:
        store.close()
    # the update's derivation from its observations and moved views
    want = {lid: {o.stamp_ns for o in v if o.source == "drive"} for lid, v in obs.observations.items()}
    for lid, stamps in obs.moved_stamps.items():
        want[lid] = want.get(lid, set()) | stamps
    want = {lid: v for lid, v in want.items() if v}
    assert obs.drive_stamps == want and sum(map(len, want.values())) > len(want)
    sess = _session(db, views, reach)
    for k, lf in enumerate(frames):
        sess.step(lf)
        if (k + 1) % 2 == 0:
            sess.take_batch()
    final = sess.take_batch(final=True)
    assert final.observer.observations == {}  # handed on with the batches
    assert final.observer.drive_stamps == want


def test_a_full_writer_queue_refuses_and_a_cap_on_landmarks_is_one_error(survey, live_frames, tmp_path):
    street, db, _u, _v = survey
    frames, views, reach = live_frames
    store = open_store(str(db))
    with pytest.raises(ValueError, match="more than map_max_landmarks 1"):
        L.load_near(store, views, reach, 1)
    store.close()
    gate = __import__("threading").Event()

    def slow_open(spec):  # the writer's store opens only when the test says so: its queue fills meanwhile
        gate.wait(30)
        return open_store(spec)

    live_db = tmp_path / "q.db"
    shutil.copy(db, live_db)
    w = L.MapWriter(str(live_db), "live:q", MapConfig(), max_batches=1, opener=slow_open)
    assert w.put(L.Batch(1, [1])) and not w.room() and not w.put(L.Batch(2, [2]))
    gate.set()
    assert w.close()
    assert w.written == 1 and w.failed == 0


def test_held_landmarks_query_is_the_rtree_query(survey, live_frames):
    _street, db, _u, _v = survey
    frames, views, reach = live_frames
    store = open_store(str(db))
    try:
        held = L.HeldLandmarks(L.load_near(store, views, reach, 100_000))
        from objcd_ros.mapping.visibility import frustum_aabb

        for lf in frames:
            lo, hi = frustum_aabb(lf.view.K, lf.view.T, lf.view.size, MapConfig().far_m)
            assert [lm.id for lm in held(lo, hi)] == store.ids_in_box(lo, hi)
    finally:
        store.close()


def _rows_of(spec: str) -> tuple:
    """(evidence per landmark of the non-survey drive, status / totals per landmark) through the store API."""
    store = open_store(spec)
    try:
        ev = {r[0]: tuple(r[1:]) for r in store.con.execute(
            "SELECT e.landmark_id, e.same, e.changed, e.missed, e.appeared FROM evidence e JOIN drives d"
            " ON d.id = e.drive_id WHERE d.kind = 'drive'").fetchall()}
        st = {r[0]: (r[1], round(float(r[2]), 4), *r[3:]) for r in store.con.execute(
            "SELECT id, status, confidence, n_same, n_changed, n_missed, n_appeared FROM landmarks").fetchall()}
    finally:
        store.close()
    return ev, st


def test_the_writer_on_postgresql_gives_the_same_store(survey, live_frames, request):
    """map_db may be a postgresql:// URL: the survey built there by build_map, the live batches written
    there by the writer thread: the same evidence and statuses as objcd map update on SQLite."""
    from pg_server import server_bindir

    if server_bindir() is None:
        pytest.skip("no PostgreSQL server binary (Debian's postgresql package) on this machine")
    street, _db, updated, values = survey
    frames, views, reach = live_frames
    url = request.getfixturevalue("pg_server").fresh_db()
    build_map(str(street / "map"), url, values, MapConfig(), log=lambda s: None)
    sess = _session(url, views, reach)
    w = L.MapWriter(url, sess.drive_id, MapConfig(), max_batches=4)
    for k, lf in enumerate(frames):
        sess.step(lf)
        if (k + 1) % 4 == 0:
            assert w.put(sess.take_batch())
    assert w.put(sess.take_batch(final=True)) and w.close()
    assert w.failed == 0, w.last_error
    assert _rows_of(url) == _rows_of(str(updated))


def test_landmarks_added_before_the_first_frame_give_the_same_session(survey, live_frames):
    """A session that starts empty and is given the landmarks (``LiveSession.add``) is the session made
    with them: the same evidence (positioned and tentative ones, the rays given through
    ``HeldLandmarks.tentative_near``); adding them again adds nothing."""
    _street, db, _u, _v = survey
    frames, views, reach = live_frames
    whole = _session(db, views, reach)
    store = open_store(str(db))
    try:
        lms, tent = L.load_near(store, views, reach, 100_000), L.load_tentative(store, 100_000)
        held = {lm.id for lm in lms}
        assert L.load_near(store, views, reach, 100_000, held) == []
        assert L.load_tentative(store, 100_000, held=held | {lm.id for lm in tent[0]})[0] == []
        with pytest.raises(ValueError, match=r"\(and 1 held\), more than map_max_landmarks"):
            L.load_near(store, views, reach, len(lms), {-1})
    finally:
        store.close()
    late = L.LiveSession([], MapConfig(), L.new_drive_id("/test/change_node"))
    assert len(late.held) == 0 and late.add(lms, tent) == len(lms) + len(tent[0]) > len(lms) > 0
    assert late.add(lms, tent) == 0 and late.held.ids() == whole.held.ids()
    for lf in frames:
        a, b = whole.step(lf), late.step(lf)
        assert [(s.landmark.id, s.status, s.frame_kind) for s in a.landmarks] == \
               [(s.landmark.id, s.status, s.frame_kind) for s in b.landmarks]
    assert {k: vars(c) for k, c in whole.session.items()} == {k: vars(c) for k, c in late.session.items()}


def _shift(x_m: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x_m
    return T


def test_the_node_map_reads_the_landmarks_of_a_keyframe_that_comes_later(survey, live_frames, tmp_path):
    """change_node's NodeMap configured with no keyframe holds no landmark; the survey keyframes that
    come later (as on the keyframes topic) have their landmarks read at the next frame (counted in the
    diagnostics), and the frames after give evidence as a session loaded with them from the start."""
    from objcd_ros.ros.map_node import NodeMap

    street, db, _u, values = survey
    frames, views, reach = live_frames
    store = open_store(str(db))
    values = {**survey_values(values, store), "map_db": str(db), "map_params": "", "map_db_write": False,
              "map_max_landmarks": 100_000}
    store.close()
    logs = []
    pipe = seams.open_pipeline(values, None, lambda s: None)
    try:
        nm = NodeMap(values, pipe, "/test/late", lambda level, text: logs.append((level, text)))
        assert nm.landmarks == [] and any("until one arrives on the keyframes topic" in t for _l, t in logs)
        nm.start()
        nm._load_new_keyframes(nm.session)
        assert len(nm.session.held) == 0 and nm.diagnostics()["map_keyframes_mapped_later"] == "0"
        load_survey_keyframes(pipe, str(street / "map"), values)  # the keyframes arrive
        nm._load_new_keyframes(nm.session)
        d = nm.diagnostics()
        assert int(d["map_keyframes_mapped_later"]) == len(pipe.store.keyframes()) and d["map_keyframes_not_mapped"] == "0"
        whole = _session(db, views, reach)
        assert nm.session.held.ids() == whole.held.ids()
        nm._load_new_keyframes(nm.session)  # nothing new: the store is not read again
        assert nm.diagnostics()["map_keyframes_mapped_later"] == d["map_keyframes_mapped_later"]
        for lf in frames:
            a, b = whole.step(lf), nm.session.step(lf)
            assert [(s.landmark.id, s.status) for s in a.landmarks] == [(s.landmark.id, s.status) for s in b.landmarks]
        nm.stop()
        nm.start()  # the next activation holds them from the start
        assert nm.session.held.ids() == whole.held.ids()
        nm.stop()
        # a keyframe whose landmarks are more than map_max_landmarks: logged, counted, not held
        capped = NodeMap({**values, "map_max_landmarks": 1}, seams.open_pipeline(values, pipe.model, lambda s: None),
                         "/test/capped", lambda level, text: logs.append((level, text)))
        capped.start()
        kf = pipe.store.keyframes()[0]
        capped.pipeline.store.add(kf)
        capped._load_new_keyframes(capped.session)
        assert capped.diagnostics()["map_keyframes_not_mapped"] == "1" and len(capped.session.held) == 0
        assert any(lv == "error" and "more than map_max_landmarks 1" in t for lv, t in logs)
        capped._load_new_keyframes(capped.session)  # not read again at every frame
        assert capped.diagnostics()["map_keyframes_not_mapped"] == "1"
        capped.stop()
        capped.start()  # the next activation reads them again: over the cap, one error, the activation goes on
        d = capped.diagnostics()
        assert d["map_reloads_failed"] == "1" and capped.session is not None and len(capped.session.held) == 0
        capped.stop()
        # a keyframe sent again with a corrected pose is read again; one no longer held is forgotten
        nm.start()
        before = int(nm.diagnostics()["map_keyframes_mapped_later"])
        moved = type(kf)(kf.keyframe_id, type(kf.frame)(**{**vars(kf.frame), "pose": kf.frame.pose @ _shift(30.0)}))
        pipe.store.add(moved)
        nm._load_new_keyframes(nm.session)
        assert int(nm.diagnostics()["map_keyframes_mapped_later"]) == before + 1
        assert len(nm.covered) == len(pipe.store.keyframes())
        nm.stop()
    finally:
        pipe.close()


def test_a_dropped_batch_leaves_no_negative_counts_when_the_drive_end_gives_views_back(tmp_path):
    """A moved sign (``test_a_moved_sign_is_a_removal_and_a_new_sign``) through a live session in 5-frame
    batches equals ``map update``; with batch 2 dropped (the node's writer too far behind) and forgotten
    (``Observer.forget``), the drive's end gives back only the views the store got: no negative counts."""
    import test_mapping_accuracy as A
    from objcd_ros.mapping.store import MapStore

    (X, wh, cat), bin_b = A.SIGN, A.BINS["bin_b"]
    base = str(tmp_path / "base.db")
    ids = A._survey_from(base, [(X, wh, cat, A.KEYS[5:8], 0.05), (*bin_b, A.KEYS[:3], 0.05)])
    frames = A._near_drive([((X[0] + 1.8, X[1], X[2]), wh, cat), bin_b])

    def sign_row(db):
        with MapStore(db) as st:
            return st.con.execute("SELECT same, missed, scored FROM evidence WHERE landmark_id = ? AND drive_id > 1",
                                  (ids[0],)).fetchall()

    def live(db, drop):
        cfg = MapConfig()
        with MapStore(db) as st:
            lms = L.load_near(st, [(A.K, v.T) for v in A.KEYS], 200.0, 10**6)
        sess = L.LiveSession(lms, cfg, L.new_drive_id("/t"))
        with MapStore(db) as st:
            k = 0
            for f in frames:
                sess.step(f)
                if len(sess.pending) >= 5:
                    b = sess.take_batch()
                    k += 1
                    if k == drop:
                        sess.observer.forget(b.observations)
                        continue
                    L.write_batch(st, sess.drive_id, b, cfg, {})
            L.write_batch(st, sess.drive_id, sess.take_batch(final=True), cfg, {})

    upd = str(tmp_path / "update.db")
    shutil.copy(base, upd)
    A._run(upd, frames)
    for drop in (None, 2):
        db = str(tmp_path / f"live{drop}.db")
        shutil.copy(base, db)
        live(db, drop)
        if drop is None:
            assert sign_row(db) == sign_row(upd) and sign_row(upd)[0][:2] == (0, 20)
        else:
            same, missed, _ = sign_row(db)[0]
            assert same == 0 and missed == 15  # batch 2's five views never counted, never given back
