"""The per-drive vote (``evidence.vote``): a change of the sums stands only where every drive that saw the
landmark enough calls it a change; a drive that saw it less does not veto. Hand-built counts, then drives
written by the real update path (``update.write_drive``) on both backends, the votes and reason in
``objcd map history``, and a store of schema version 3 migrated to the current one."""
from __future__ import annotations

import argparse

import numpy as np
import pytest

from objcd_ros.mapping import update as U
from objcd_ros.mapping.commands import _history
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Counts, Landmark, decide, vote
from objcd_ros.mapping.observe import Observer
from objcd_ros.mapping.schema import SCHEMA_VERSION
from objcd_ros.mapping.store import open_store

from pg_server import pg_server  # noqa: F401  (the session's PostgreSQL server)
from test_mapping_backends import _survey, spec  # noqa: F401
from test_mapping_store_bounds import UNDO_4, UNDO_5, to_version

CFG = MapConfig()


def _lm(origin="map", X=(10.0, 4.0, 1.0)):
    return Landmark("traffic_sign", None if X is None else np.array(X), np.array([0.8, 1.0]), 0.1, origin=origin,
                    survey_views=3)


def test_a_drive_that_saw_it_enough_vetoes_a_change_of_the_sums():
    lm = _lm()
    # drive 1: 3 same + 1 changed (saw it as surveyed); drive 2: 9 changed. Sums 3 / 10: CHANGED (0.77)
    per = [(2, Counts(same=3, changed=1)), (3, Counts(changed=9))]
    assert decide(lm, Counts(same=3, changed=10), CFG)[0] == "CHANGED"
    v = vote(lm, per, CFG)
    assert v.status == "UNCHANGED" and v.votes == [(2, "UNCHANGED"), (3, "CHANGE")]
    assert "drive 2 saw it unchanged in 3 of 4 views" in v.reason and v.total == Counts(same=3, changed=10)
    assert 0.0 <= v.confidence <= 1.0
    # DISAPPEARED: drive 1 saw it 4 times, drive 2 missed it 20 times (sums 20 / 24 missed)
    per = [(2, Counts(same=4)), (3, Counts(missed=20))]
    assert decide(lm, Counts(same=4, missed=20), CFG)[0] == "DISAPPEARED"
    assert vote(lm, per, CFG).status == "UNCHANGED"
    # a tentative landmark's ray evidence votes the same way
    assert vote(_lm(X=None), per, CFG).status == "UNCHANGED"
    # vote_min_views 0: the sums alone, as before
    assert vote(lm, per, MapConfig(vote_min_views=0)).status == "DISAPPEARED"


def test_a_drive_that_saw_it_less_does_not_veto_and_changed_or_missed_views_are_no_veto():
    lm = _lm()
    v = vote(lm, [(2, Counts(same=2, changed=1)), (3, Counts(changed=9))], CFG)  # drive 1: 3 views, no vote
    assert v.status == "CHANGED" and v.votes == [(2, ""), (3, "CHANGE")]
    v = vote(lm, [(2, Counts(same=1, changed=4)), (3, Counts(changed=6))], CFG)  # same 1 of 5 <= 0.3: a change
    assert v.status == "CHANGED" and v.votes == [(2, "CHANGE"), (3, "CHANGE")]
    # a replaced car: drive 1 all changed, drive 2 mostly missed and a few same (11 of 38 <= 0.3): no veto
    per = [(2, Counts(changed=39)), (3, Counts(same=11, changed=3, missed=24))]
    assert vote(lm, per, CFG).status == decide(lm, Counts(same=11, changed=42, missed=24), CFG)[0] == "CHANGED"
    one = vote(lm, [(2, Counts(same=1, changed=4))], CFG)  # one drive: exactly the sums' decision
    assert (one.status, one.confidence) == decide(lm, Counts(same=1, changed=4), CFG)
    one = vote(lm, [(2, Counts(same=2, changed=5))], CFG)  # (one drive cannot veto itself: 2 of 7 <= 0.3)
    assert one.status == "CHANGED"
    few = [(2, Counts(missed=2)), (3, Counts(missed=2))]  # no drive votes: the sums decide
    assert vote(lm, few, CFG).status == "DISAPPEARED"
    # an APPEARED drive-born object is not put to the vote (its birth drive has no expected views)
    new = _lm("drive")
    assert vote(new, [(2, Counts(appeared=6)), (3, Counts(same=4, missed=1))], CFG).status == "APPEARED"


def _drive(store, fp, evidence):
    obs = Observer(CFG, lambda lo, hi: [])
    for lid, c in evidence.items():
        obs.evidence[lid] = c
        obs.stamps[lid] = (5, 9)
    summ = U.DriveSummary(bag=fp)
    U.write_drive(store, "/nonexistent/" + fp, fp, obs, [], CFG, summ, [5, 9])
    assert summ.outcome == "written"
    return summ


def _hist(spec, lid, capsys):  # noqa: F811
    assert _history(argparse.Namespace(db=spec, id=str(lid), map_command="history")) == 0
    return capsys.readouterr().out


def test_drives_written_by_update_vote_and_history_says_why(spec, capsys):  # noqa: F811
    _survey(spec)
    with open_store(spec) as st:
        a, b = [lm.id for lm in st.landmarks() if lm.X is not None][:2]
        _drive(st, "drive-1", {a: Counts(same=3, changed=1), b: Counts(same=1, changed=1)})
        s2 = _drive(st, "drive-2", {a: Counts(changed=9), b: Counts(changed=6)})
        got = {lm.id: lm for lm in st.landmarks([a, b])}
        assert got[a].status == "UNCHANGED"  # drive 1 saw it as surveyed in 3 of 4 views: no change
        assert got[b].status == "CHANGED"  # drive 1 saw it in 2: it does not veto
        assert (got[a].counts, got[b].counts) == (Counts(same=3, changed=10), Counts(same=1, changed=7))
        assert s2.events == {"UNOBSERVED -> CHANGED": 1}
        assert st.decision(a)["votes"] == [(2, "UNCHANGED"), (3, "CHANGE")]
        reason = st.con.execute("SELECT reason FROM events WHERE landmark_id = ? ORDER BY id DESC LIMIT 1",
                                (b,)).fetchone()[0]
        assert reason.startswith("CHANGED: the sums, and no drive that saw it in >= 4 views (1) saw it unchanged")
    out = _hist(spec, a, capsys)
    assert "same 3, changed 1, missed 0, appeared 0 (stamps 5..9); votes UNCHANGED" in out
    assert "votes CHANGE" in out and "decision: UNCHANGED: the sums say CHANGED, but drive 2 saw it unchanged" in out
    out = _hist(spec, b, capsys)
    assert "too few views to vote" in out and "-> CHANGED" in out and "no drive that saw it" in out


def test_a_version_3_store_migrates_and_then_votes(spec, capsys):  # noqa: F811
    _survey(spec)
    with open_store(spec) as st:
        a = next(lm.id for lm in st.landmarks() if lm.X is not None)
        _drive(st, "drive-1", {a: Counts(same=3, changed=1)})
        to_version(st, 3, *UNDO_5, *UNDO_4)  # the store as schema 3 wrote it: no decision / reason columns
    with open_store(spec) as st:  # opening migrates; the old rows stay, undecided by a vote
        if spec.startswith("postgresql"):
            assert dict(st.con.execute("SELECT key, value FROM meta").fetchall())["schema_version"] == "5"
        else:
            assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 5
        assert st.decision(a) is None and st.landmarks([a])[0].status == "UNCHANGED"
    assert "decision:" not in _hist(spec, a, capsys)
    with open_store(spec) as st:
        _drive(st, "drive-2", {a: Counts(changed=9)})  # the first vote: over both drives' rows
        assert st.landmarks([a])[0].status == "UNCHANGED"
        assert st.decision(a)["votes"] == [(2, "UNCHANGED"), (3, "CHANGE")]


@pytest.mark.parametrize("bad", ["not json", '{"reason": 1}', '{"reason": "x", "votes": [[1]]}'])
def test_an_unreadable_decision_is_said_not_raised(tmp_path, bad):
    db = str(tmp_path / "MAP.db")
    _survey(db)
    with open_store(db) as st:
        st.con.execute("UPDATE landmarks SET decision = ? WHERE id = 1", (bad,))
        d = st.decision(1)
    assert d["votes"] == [] and (d["reason"] == "unreadable decision" or d["reason"] == "1")


def test_the_votes_read_per_landmark_are_bounded_and_the_older_drives_summed(spec, monkeypatch):  # noqa: F811
    """A landmark with more drives than MAX_DRIVE_VOTES: the latest ones are read one by one, the older
    ones' rows summed into one (drive id OLDER_DRIVES); the totals stay those of every drive (both backends)."""
    import objcd_ros.mapping.store as S
    from objcd_ros.mapping.schema import OLDER_DRIVES

    monkeypatch.setattr(S, "MAX_DRIVE_VOTES", 2)
    _survey(spec)
    with open_store(spec) as st:
        a = next(lm.id for lm in st.landmarks() if lm.X is not None)
        for k in range(5):
            _drive(st, f"drive-{k}", {a: Counts(same=1 + k, missed=1)})
        per = st.drive_evidence([a])[a]
        lm = st.landmarks([a])[0]
        dec = st.decision(a)
    assert [d for d, _c in per][0] == OLDER_DRIVES and len(per) == 3
    assert per[0][1] == Counts(same=1 + 2 + 3, missed=3)  # the three oldest drives, summed
    assert [c for _d, c in per[1:]] == [Counts(same=4, missed=1), Counts(same=5, missed=1)]
    assert lm.counts == Counts(same=15, missed=5) and len(dec["votes"]) == 3


def test_a_decision_too_long_is_said_not_read_whole(tmp_path):
    db = str(tmp_path / "MAP.db")
    _survey(db)
    with open_store(db) as st:
        st.con.execute("UPDATE landmarks SET decision = ? WHERE id = 1", ('{"reason": "' + "x" * 1_000_001 + '"}',))
        d = st.decision(1)
    assert d["votes"] == [] and d["reason"] == "unreadable decision (1000015 characters)"
