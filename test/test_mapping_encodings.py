"""Survey encodings stored at `objcd map build` (mapping/encodings.py): `objcd map update` reads them
instead of running the model on the survey keyframes again, and ends with exactly the store that
re-detecting gives (a real street, the shipped model detecting); another model or other detection
settings, a store built before schema 2 (migrated), a keyframe from another bag, and damaged or
oversized rows (a hostile store) fall back to re-detecting with one log line; both backends store
and read the rows alike."""
from __future__ import annotations

import json
import shutil
import sqlite3

import numpy as np
import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
from objcd_ros.mapping import encodings as E
from objcd_ros.mapping import seams
from objcd_ros.mapping.build import build_map, read_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.export import iter_records
from objcd_ros.mapping.schema import SCHEMA_VERSION
from objcd_ros.mapping.store import open_store
from objcd_ros.mapping.update import update_map

from pg_server import pg_server  # noqa: F401
from test_mapping_backends import _content, spec  # noqa: F401  (spec: a store on each backend)
from test_mapping_store_bounds import UNDO_4, UNDO_5  # noqa: E402


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """A survey and a drive (the shipped model detects), the map built once, the model loaded once."""
    out = tmp_path_factory.mktemp("enc") / "street"
    write_demo_bags(out, BagConfig(live_frames=6, seed=5))
    values = seams.load_params(None, {})
    model = seams.open_pipeline(values, None, lambda s: None).model
    built = out.parent / "BUILT.db"
    build_map(str(out / "map"), str(built), values, MapConfig(), model=model, log=lambda s: None)
    return {"dir": out, "built": built, "values": values, "model": model, "drive": str(out / "drive")}


def _update(street, db, values=None) -> list:
    lines: list = []
    update_map(str(db), [street["drive"]], values or street["values"], MapConfig(), model=street["model"],
               log=lines.append)
    return lines


def _copy(street, tmp_path, name: str, sql: str = "") -> str:
    db = tmp_path / name
    shutil.copy(street["built"], db)
    if sql:
        con = sqlite3.connect(db)
        con.executescript(sql)
        con.close()
    return str(db)


def _same(a: str, b: str) -> None:
    """The same export and the same rows in every table (wall-clock times and the survey encodings,
    which the tests alter, aside)."""
    assert list(iter_records(a)) == list(iter_records(b))
    ca, cb = _content(a), _content(b)
    ca.pop("survey_encodings")
    cb.pop("survey_encodings")
    assert ca == cb


def test_build_stores_one_encoding_per_keyframe(street):
    with open_store(str(street["built"])) as st:
        n = st.con.execute("SELECT COUNT(*), COUNT(DISTINCT model_key), MAX(length(data)) FROM survey_encodings"
                           ).fetchone()
        assert n[0] == len(st.keyframes()) > 0 and n[1] == 1 and 0 < n[2] < E.MAX_BLOB_BYTES
        assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 5


def test_update_from_stored_encodings_equals_re_detecting(street, tmp_path):
    cached = _copy(street, tmp_path, "CACHED.db")
    lines = _update(street, cached)
    n = len(open_store(cached).keyframes())
    assert any(f"({n} from their stored encodings)" in ln for ln in lines), lines
    assert not any("detecting the survey keyframes again" in ln for ln in lines), lines
    # the same store with the rows made by another model / settings: the model runs on the survey again
    other = _copy(street, tmp_path, "OTHER.db", "UPDATE survey_encodings SET model_key = 'another model';")
    lines = _update(street, other)
    said = [ln for ln in lines if "detecting the survey keyframes again" in ln]
    assert len(said) == 1 and "1 other model(s) or setting(s)" in said[0], lines
    assert any("(0 from their stored encodings)" in ln for ln in lines), lines
    _same(cached, other)


def test_store_of_schema_1_is_migrated_and_re_detects(street, tmp_path):
    old = _copy(street, tmp_path, "V1.db", "DROP TABLE survey_encodings; DROP TABLE tentative_rtree; "  # a schema-1 store
                "DROP INDEX observations_landmark_source; DELETE FROM meta WHERE key = 'tentative_ray_depth_m'; "
                + "; ".join(UNDO_5 + UNDO_4) + "; PRAGMA user_version = 1;")
    lines = _update(street, old)
    assert sum("holds none (built before schema 2)" in ln for ln in lines) == 1, lines
    with open_store(old) as st:
        assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert st.counts()["survey_encodings"] == 0
        assert st.counts()["tentative_rtree"] == len(st.tentative_ids()) > 0  # migration 3 indexed them
    cached = _copy(street, tmp_path, "CACHED.db")
    _update(street, cached)
    _same(cached, old)


def test_hostile_rows_fall_back_to_the_model(street, tmp_path):
    """Garbage, a truncated blob, wrong shapes, NaNs, a keyframe from another bag: each re-detected."""
    cached = _copy(street, tmp_path, "CACHED.db")
    _update(street, cached)
    for k, sql in enumerate([
            "UPDATE survey_encodings SET data = randomblob(5000) WHERE rowid = 1;",
            "UPDATE survey_encodings SET data = substr(data, 1, length(data) - 9) WHERE rowid = 2;",
            "UPDATE survey_encodings SET meta = '{\"image_size\": [1, 2]}';",
            "UPDATE survey_encodings SET meta = 'not json' WHERE rowid = 3;",
            "UPDATE survey_encodings SET digest = 'another keyframe' WHERE rowid = 1;"]):
        db = _copy(street, tmp_path, f"BAD{k}.db", sql)
        lines = _update(street, db)
        said = [ln for ln in lines if "detecting the survey keyframes again" in ln]
        assert len(said) == 1, (sql, lines)
        _same(cached, db)


def test_unpack_checks_tensors_against_the_model(street):
    import torch
    from safetensors.torch import load, save

    pipe = seams.open_pipeline(street["values"], street["model"], lambda s: None)
    try:
        made = E.made_at_build(pipe)
        read_survey(pipe, str(street["dir"] / "map"), street["values"], encodings=made)
    finally:
        pipe.close()
    row = made.made[0]
    size = tuple(json.loads(row.meta)["image_size"])
    view, names = E.unpack(row, street["model"], size)
    assert names is None and view.graph.boxes is view.boxes and view.image_size == size

    def bad(**change) -> str:
        t = load(row.data)
        t.update(change)
        with pytest.raises(ValueError) as e:
            E.unpack(E.EncodingRow(row.stamp_ns, row.digest, row.meta, save(t)), street["model"], size)
        return str(e.value)

    t = load(row.data)
    n, C = t["O"].shape[:2]
    assert "O has shape" in bad(O=torch.zeros(n, C + 1, 7, 7))
    assert "not finite" in bad(scores=torch.full((n,), float("nan")))
    assert "is torch.float64" in bad(boxes=t["boxes"].double())
    assert "edges outside" in bad(edges=torch.full_like(t["edges"], n))
    assert "labels outside" in bad(labels=torch.full_like(t["labels"], 10**6))
    assert "unexpected" in bad(extra=torch.zeros(1))
    with pytest.raises(ValueError, match="another image size"):
        E.unpack(row, street["model"], (size[0] + 1, size[1]))


def test_key_follows_model_and_detection_settings(street):
    import torch

    pipe = seams.open_pipeline(street["values"], street["model"], lambda s: None)
    try:
        k0 = E.model_key(pipe)
        pipe.set_thresholds(gamma=0.3, change_threshold=0.4)  # matching thresholds: the encodings hold
        assert E.model_key(pipe) == k0
        pipe.set_thresholds(score_threshold=0.123)
        k1 = E.model_key(pipe)
        assert k1 != k0
        p = next(iter(pipe.model.parameters()))
        with torch.no_grad():
            old = p.detach().clone()
            p.view(-1)[0] += 1.0
            try:
                assert E.model_key(pipe) not in (k0, k1)  # other weights
            finally:
                p.copy_(old)
        assert E.model_key(pipe) == k1
    finally:
        pipe.close()


def test_rows_round_trip_and_size_cap_on_both_backends(spec, street):  # noqa: F811
    from test_mapping_backends import _survey

    _survey(spec)
    rows = [E.EncodingRow(10**9 * k, f"d{k}", '{"image_size": [2, 3]}',
                          bytes((np.arange(k * 100) % 251).astype(np.uint8))) for k in (1, 2, 3)]
    with open_store(spec) as st:
        with st.transaction() as con:
            st.add_survey_encodings(con, 1, "key", rows)
            st.add_survey_encodings(con, 1, "key", rows[:1])  # again: kept, not doubled
        got, big = st.survey_encodings("key", 10**6, 100)
        assert big == 0 and [got[r.stamp_ns] for r in rows] == rows
        got, big = st.survey_encodings("key", 250, 100)  # longer rows are not read
        assert big == 1 and sorted(got) == [10**9, 2 * 10**9]
        assert st.survey_encodings("other", 10**6, 100) == ({}, 0)
        assert st.survey_encoding_keys() == 1


def test_fleet_worker_reads_the_encodings(street, tmp_path):
    from objcd_ros.fleet.work import DriveWorker

    db = _copy(street, tmp_path, "FLEET.db")
    w = DriveWorker(street["values"], str(street["dir"] / "map"), model=street["model"], store=db)
    try:
        assert w.encodings.hits == w.keyframes > 0 and w.survey_note() == ""
    finally:
        w.close()
    w = DriveWorker(street["values"], str(street["dir"] / "map"), model=street["model"],
                    store=str(tmp_path / "gone.db"))
    try:
        assert w.encodings.hits == 0 and "cannot read" in w.survey_note()
    finally:
        w.close()
