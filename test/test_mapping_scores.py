"""The change scores of a landmark's views (``evidence.score_change``): a replaced object of the same
category whose views each stay below the per-view threshold, but are consistently higher than an
unchanged one's, is CHANGED after two drives; a few high views among many low ones are not. Hand-built
counts, then the real Observer and update path over exact geometry, then schema 5 (the columns, the
backfill of a version 4 store on both backends, history and export)."""
from __future__ import annotations

import argparse
import io
import json
import math

import numpy as np
import pytest

from objcd_ros.data.camera import camera_pose
from objcd_ros.mapping import update as U
from objcd_ros.mapping.commands import _history
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Counts, Landmark, Observation, decide, score_vote, view_logodds, vote
from objcd_ros.mapping.export import write_csv, write_jsonl
from objcd_ros.mapping.observe import LiveFrame, Observer
from objcd_ros.mapping.schema import SCHEMA_VERSION
from objcd_ros.mapping.store import MapStore, open_store
from objcd_ros.mapping.tracks import View

from pg_server import pg_server  # noqa: F401  (the session's PostgreSQL server)
from test_mapping_backends import _survey, spec  # noqa: F401
from test_mapping_observe import K, SIZE, SURVEY, _box, _detected, _survey_store
from test_mapping_store_bounds import UNDO_5, to_version

CFG = MapConfig()


def _lm(X=(10.0, 4.0, 1.0), origin="map"):
    return Landmark("traffic_sign", None if X is None else np.array(X), np.array([0.6, 0.6]), 0.1, origin=origin,
                    survey_views=3)


def _views(ps, cfg=CFG):
    """The counts of one drive whose views the change net scored ``ps`` (changed above the per-view floor)."""
    hi = max(CFG.change_score_min, 0.5)
    return Counts(same=sum(p <= hi for p in ps), changed=sum(p > hi for p in ps), scored=len(ps),
                  logodds=sum(view_logodds(p, cfg.logodds_clip) for p in ps))


def test_views_below_the_per_view_threshold_but_consistently_high_are_a_change():
    rng = np.random.default_rng(3)
    replaced = [_views(rng.uniform(0.675, 0.699, 12)) for _ in range(2)]  # every view below change_score_min
    unchanged = [_views(rng.uniform(0.25, 0.55, 12)) for _ in range(2)]
    lm = _lm()
    per = [(2, replaced[0]), (3, replaced[1])]
    assert replaced[0].changed == replaced[1].changed == 0
    assert decide(lm, replaced[0].add(replaced[1]), CFG)[0] == "UNCHANGED"  # the counts alone
    v = vote(lm, per, CFG)
    assert v.status == "CHANGED" and v.score_votes == [(2, "CHANGE"), (3, "CHANGE")]
    assert "on the change scores" in v.reason and 0.0 < v.confidence <= 1.0
    assert vote(lm, per, MapConfig(logodds_drives=0)).status == "UNCHANGED"  # without the rule
    u = vote(lm, [(2, unchanged[0]), (3, unchanged[1])], CFG)
    assert u.status == "UNCHANGED" and u.score_votes == [(2, "UNCHANGED"), (3, "UNCHANGED")]
    # one drive is not enough (its errors are systematic), nor one that says otherwise, nor a drive-born or
    # a tentative landmark (no keyframe box to compare)
    assert vote(lm, per[:1], CFG).status == "UNCHANGED"
    assert vote(lm, [per[0], (3, unchanged[1])], CFG).status == "UNCHANGED"
    assert vote(lm, [per[0], (3, _views([0.3, 0.3])), per[1]], CFG).status == "CHANGED"  # 2 views: no vote
    assert vote(_lm(origin="drive"), per, CFG).status != "CHANGED"
    assert vote(_lm(X=None), per, CFG).status == "UNCHANGED"


def test_a_few_high_views_among_many_low_are_no_change():
    ps = [0.99] * 3 + [0.3] * 12  # a passing look-alike: three confident views, twelve of the object itself
    per = [(2, _views(ps)), (3, _views(ps))]
    assert per[0][1].changed == 3 and per[0][1].mean_logodds < 0
    v = vote(_lm(), per, CFG)
    assert v.status == "UNCHANGED" and v.score_votes == [(2, "UNCHANGED"), (3, "UNCHANGED")]
    # the clip: one view at p = 1 - 1e-12 weighs as much as one at 0.953, not 27
    assert view_logodds(1 - 1e-12, 3.0) == pytest.approx(3.0) and view_logodds(0.5, 3.0) == 0.0
    assert score_vote(_views([0.99] * 5), CFG) == ""  # fewer than logodds_views scored views


# ---- the real Observer and update path (exact geometry, no model): the change net is a table by landmark
P = {"kept": 0.40, "gone": None, "replaced": 0.69, "sign": 0.45}  # "replaced": a bin of another model
FLICKER = "gone"  # 0.99 in every fifth frame (a look-alike passing), else 0.30


def _frames(n: int = 25):
    names = list(SURVEY)
    key = 2 * 10**9  # the survey's third keyframe: every landmark has its box there (_survey_store)
    T0 = camera_pose(3.0 * 2, -1.0, 1.5, yaw=math.radians(math.sin(2)))
    kf_boxes = np.array([_box(X, wh, K, T0) for X, wh, _ in SURVEY.values()])
    out = []
    for i in range(n):
        T = camera_pose(8.0 + 0.6 * i, -1.3 + 0.3 * math.sin(i / 3), 1.45, yaw=math.radians(6 * math.sin(i / 4)))
        boxes, cats = [], []
        for X, wh, cat in SURVEY.values():
            b = _detected(_box(X, wh, K, T))
            if b is not None:
                boxes.append(b)
                cats.append(cat)

        def table(ki, li, i=i):
            return np.array([(0.99 if i % 5 == 0 else 0.30) if names[k] == FLICKER else P[names[k]] for k in ki])

        out.append(LiveFrame(View(5 * 10**9 + i * 10**8, K, T, SIZE, i), np.array(boxes).reshape(-1, 4), cats,
                             np.ones(len(boxes)), None, key, kf_boxes, None, table, 0.5))
    return out


def _drive(store, fp, cfg):
    obs = Observer(cfg, U.LandmarkCache(store), cfg.live_max_gap)
    for lf in _frames():
        obs.step(lf)
    summ = U.DriveSummary(bag=fp)
    U.write_drive(store, "/" + fp, fp, obs, U._candidates(obs, store, cfg, summ), cfg, summ, [1])
    return obs


@pytest.mark.parametrize("rule", [1, 0])
def test_two_drives_of_a_replaced_bin_below_the_per_view_threshold_make_it_changed(tmp_path, rule):
    db = str(tmp_path / "MAP.db")
    ids = _survey_store(db)
    cfg = MapConfig(logodds_drives=2 * rule)
    with MapStore(db) as st:
        obs = _drive(st, "drive-1", cfg)
        ev = obs.evidence
        assert ev[ids["replaced"]].changed == 0 and ev[ids["replaced"]].scored >= cfg.logodds_views
        assert ev[ids["replaced"]].logodds == pytest.approx(ev[ids["replaced"]].scored * math.log(0.69 / 0.31))
        assert ev[ids["gone"]].changed > 0 and ev[ids["gone"]].mean_logodds < 0
        assert {lm.id: lm.status for lm in st.landmarks()}[ids["replaced"]] == "UNCHANGED"  # one drive
        _drive(st, "drive-2", cfg)
        status = {lm.id: lm.status for lm in st.landmarks()}
        assert status[ids["kept"]] == status[ids["gone"]] == "UNCHANGED"
        assert status[ids["replaced"]] == ("CHANGED" if rule else "UNCHANGED")
        if rule:
            assert st.decision(ids["replaced"])["score_votes"] == [(2, "CHANGE"), (3, "CHANGE")]
            assert "on the change scores" in st.decision(ids["replaced"])["reason"]


def _scored_drive(st, lid, fp, ps):
    obs = Observer(CFG, lambda lo, hi: [])
    c = _views(ps)
    c.changed += 1  # the other category's view below
    obs.evidence[lid] = c
    obs.stamps[lid] = (5, 9)
    obs.observations[lid] = [Observation("drive", 5 + k, (1.0, 2.0, 30.0, 40.0), "bollard" if k == 0 else lm_cat(st, lid),
                                         1.0, "same", 0.9, p) for k, p in enumerate([0.99] + list(ps))]
    summ = U.DriveSummary(bag=fp)
    U.write_drive(st, "/nonexistent/" + fp, fp, obs, [], CFG, summ, [5, 9])
    assert summ.outcome == "written"


def lm_cat(st, lid):
    return st.landmarks([lid])[0].category


def test_schema_5_stores_backfills_a_version_4_store_and_history_and_export_show_it(spec, capsys):  # noqa: F811
    _survey(spec)
    ps = [0.68, 0.69, 0.695, 0.69, 0.685, 0.69, 0.695]
    with open_store(spec) as st:
        a = next(lm.id for lm in st.landmarks() if lm.X is not None)
        _scored_drive(st, a, "drive-1", ps)
        _scored_drive(st, a, "drive-2", ps)
        lm = st.landmarks([a])[0]
        assert lm.status == "CHANGED" and lm.counts.scored == 2 * len(ps)
        want = sum(math.log(p / (1 - p)) for p in ps)
        assert [c.logodds for _d, c in lm.drive_counts] == pytest.approx([want, want])
        to_version(st, 4, *UNDO_5)  # the store as schema 4 wrote it: no change-score columns
    with open_store(spec) as st:  # opening migrates and fills them from the stored drive observations
        if spec.startswith("postgresql"):
            assert dict(st.con.execute("SELECT key, value FROM meta").fetchall())["schema_version"] == "5"
        else:
            assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 5
        lm = st.landmarks([a])[0]  # the other category's view (a bollard) is not the landmark's score
        assert [c.scored for _d, c in lm.drive_counts] == [len(ps), len(ps)] and lm.counts.scored == 2 * len(ps)
        assert [c.logodds for _d, c in lm.drive_counts] == pytest.approx([want, want])
        assert lm.counts.logodds == pytest.approx(2 * want)
    assert _history(argparse.Namespace(db=spec, id=str(a), map_command="history")) == 0
    out = capsys.readouterr().out
    assert f"scored {len(ps)}, mean change log-odds {want / len(ps):.2f}, scores vote CHANGE" in out
    buf = io.StringIO()
    write_jsonl(spec, buf)
    rec = next(r for r in map(json.loads, buf.getvalue().splitlines()) if r["id"] == str(a))
    assert rec["evidence"]["scored"] == 2 * len(ps) and rec["evidence"]["logodds"] == pytest.approx(2 * want)
    assert sorted(o["change_p"] for o in rec["observations"] if o["source"] == "drive")[:2] == [0.68, 0.68]
    buf = io.StringIO()
    write_csv(spec, buf)
    head = buf.getvalue().splitlines()[0].split(",")
    assert "scored" in head and "logodds" in head


def test_a_score_that_is_no_probability_counts_no_scored_view(tmp_path, monkeypatch):
    """A NaN or out-of-range change score (a hostile encoding, a distance model) adds no log-odds, and the
    drive is written (a NaN in the sums would fail the update's NOT NULL columns)."""
    db = str(tmp_path / "MAP.db")
    ids = _survey_store(db)
    monkeypatch.setitem(P, "kept", float("nan"))
    monkeypatch.setitem(P, "sign", 7.5)
    with MapStore(db) as st:
        ev = _drive(st, "drive-1", CFG).evidence
        assert ev[ids["kept"]].scored == 0 and ev[ids["sign"]].scored == 0 and ev[ids["kept"]].same > 0
        assert ev[ids["replaced"]].scored >= CFG.logodds_views  # the others' scores still count
        assert all(math.isfinite(lm.counts.logodds) for lm in st.landmarks())


def test_a_same_view_given_back_takes_its_change_score_with_it():
    """``update.settle_same`` gives a survey landmark's same views of a moved object back: their change
    scores were another object's and leave the landmark's scored views and log-odds with them."""
    obs = Observer(CFG, lambda lo, hi: [])
    views = [Observation("drive", 5 + k, (1.0, 2.0, 30.0, 40.0), "bin", 1.0, "same", 0.9, p)
             for k, p in enumerate([0.9, 0.8, 0.2])]
    for o in views:
        obs._count(7, "same", o.stamp_ns, o, view_logodds(o.change_distance, CFG.logodds_clip))
    obs.withdraw_same_view(7, views[0], True, view_logodds(0.9, CFG.logodds_clip))
    c = obs.evidence[7]
    assert (c.same, c.missed, c.scored) == (2, 1, 2)
    assert c.logodds == pytest.approx(view_logodds(0.8, 3.0) + view_logodds(0.2, 3.0))
    obs.withdraw_same_view(7, views[1], False)  # an unscored view (a ray's): the scores stay
    assert (obs.evidence[7].same, obs.evidence[7].scored) == (1, 2)
