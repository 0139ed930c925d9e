"""The map store's SQLite schema (stdlib ``sqlite3``), its version and migrations.

``PRAGMA application_id`` marks an objcd map; ``PRAGMA user_version`` is the schema
version. ``MIGRATIONS[v]`` takes a store from version v - 1 to v (``MIGRATIONS[1]``
creates it); ``migrate`` applies the missing ones in one transaction. A step is an SQL
statement or a function of the connection (run on both backends with ``?`` placeholders:
``index_tentative`` fills the tentative landmarks' index of an older store). A store of a
newer version than this code is refused, not touched.
"""
from __future__ import annotations

import sqlite3
from typing import Any, Callable, Dict, List, Union

APPLICATION_ID = 0x6F626A6D  # "objm"
SCHEMA_VERSION = 5
#: depth (m) along a tentative landmark's keyframe rays that its index box spans (``tentative_rtree``;
#: kept in ``meta`` as ``tentative_ray_depth_m``): a query with ``far_m`` beyond it reads them all
TENTATIVE_RAY_DEPTH_M = 200.0
#: survey observations read per landmark at most (``MapStore.landmarks``; the rest are counted, logged)
MAX_SURVEY_OBS = 4096
#: per landmark the evidence rows of its latest drives read one by one for the per-drive vote; the older
#: drives' rows are summed (in SQL) into one row, drive id OLDER_DRIVES (a long-lived writing node makes a
#: drive per activation: reads and the stored decision stay bounded)
MAX_DRIVE_VOTES = 256
OLDER_DRIVES = -1


def index_tentative(con: Any) -> None:
    """The ``tentative_rtree`` entries of every tentative survey landmark (migration 3: a store built
    before it); at most ``MAX_SURVEY_OBS`` survey observations read per landmark."""
    from .store import tentative_extent

    keyframes = {int(s): (k, t) for s, k, t in con.execute("SELECT stamp_ns, K, T_map_cam FROM keyframes")}
    ids = [int(r[0]) for r in con.execute("SELECT id FROM landmarks WHERE origin = 'map' AND x IS NULL ORDER BY id")]
    for lid in ids:
        rows = con.execute("SELECT stamp_ns, x1, y1, x2, y2 FROM observations WHERE landmark_id = ? AND "
                           "source = 'map' ORDER BY id LIMIT ?", (lid, MAX_SURVEY_OBS)).fetchall()
        ext = tentative_extent(rows, keyframes, TENTATIVE_RAY_DEPTH_M)
        if ext is not None:
            con.execute("INSERT INTO tentative_rtree VALUES (?, ?, ?, ?, ?, ?, ?)", (lid, *ext))


def backfill_scores(con: Any) -> None:
    """Migration 5: each drive evidence row's ``scored`` / ``logodds`` (``evidence.score_change``) from its
    stored drive observations of the landmark's category with a change score in [0, 1] (the views an
    update with a probability-scoring model counted; a store written with a distance-scoring model,
    whose scores leave [0, 1], gets none; the clip is the default ``logodds_clip``), and the landmarks'
    totals. The scores are those of the model that wrote them (its calibration, not today's). Statuses
    are not re-decided here: the next drive that sees a landmark decides it with them."""
    from .config import MapConfig
    from .evidence import view_logodds

    clip = MapConfig().logodds_clip
    acc: Dict[tuple, list] = {}
    scored = ("FROM observations o JOIN landmarks l ON l.id = o.landmark_id WHERE o.source = 'drive' AND"
              " o.change_distance IS NOT NULL AND o.category = l.category")
    if con.execute(f"SELECT COUNT(*) {scored} AND (o.change_distance < 0 OR o.change_distance > 1)").fetchone()[0]:
        return  # scores of a distance model: no log-odds (a later drive's probabilities start them)
    for lid, did, p in con.execute(f"SELECT o.landmark_id, o.drive_id, o.change_distance {scored}"):
        a = acc.setdefault((int(lid), int(did)), [0, 0.0])
        a[0] += 1
        a[1] += view_logodds(float(p), clip)
    for (lid, did), (n, lo) in sorted(acc.items()):
        con.execute("UPDATE evidence SET scored = ?, logodds = ? WHERE landmark_id = ? AND drive_id = ?",
                    (n, lo, lid, did))
    per: Dict[int, list] = {}
    for (lid, _did), (n, lo) in acc.items():
        t = per.setdefault(lid, [0, 0.0])
        t[0] += n
        t[1] += lo
    for lid, (n, lo) in sorted(per.items()):
        con.execute("UPDATE landmarks SET n_scored = ?, logodds = ? WHERE id = ?", (n, lo, lid))


#: columns a current store must have beyond its tables' first versions (a store of a development build
#: that wrote ``user_version`` 5 with only some of them is refused in one line, not read with a raw error)
REQUIRED_COLUMNS: Dict[str, tuple] = {
    "landmarks": ("decision", "assoc_x", "assoc_y", "assoc_z", "n_scored", "logodds"),
    "evidence": ("scored", "logodds"),
    "events": ("reason",),
}


def missing_columns(columns_of: Callable[[str], set]) -> List[str]:
    """``table.column`` of ``REQUIRED_COLUMNS`` that ``columns_of(table)`` lacks."""
    have = {t: columns_of(t) for t in REQUIRED_COLUMNS}
    return [f"{t}.{c}" for t, cols in REQUIRED_COLUMNS.items() for c in cols if c not in have[t]]


Step = Union[str, Callable[[Any], None]]
MIGRATIONS: Dict[int, List[Step]] = {
    1: [
        """CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT NOT NULL)""",
        # one row per bag folded into the map: the survey (kind 'survey') and every drive
        """CREATE TABLE drives(
            id INTEGER PRIMARY KEY, kind TEXT NOT NULL CHECK (kind IN ('survey', 'drive')),
            bag TEXT NOT NULL, fingerprint TEXT NOT NULL UNIQUE,
            first_stamp_ns INTEGER, last_stamp_ns INTEGER,
            frames INTEGER NOT NULL, used_frames INTEGER NOT NULL,
            stats TEXT NOT NULL, created_utc TEXT NOT NULL)""",
        # the survey's posed keyframes (visibility of new objects from the survey)
        """CREATE TABLE keyframes(
            id INTEGER PRIMARY KEY, drive_id INTEGER NOT NULL REFERENCES drives(id),
            stamp_ns INTEGER NOT NULL, frame_id TEXT NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL,
            K TEXT NOT NULL, T_map_cam TEXT NOT NULL, UNIQUE (drive_id, stamp_ns))""",
        # physical objects; x, y, z NULL while tentative (not triangulated)
        """CREATE TABLE landmarks(
            id INTEGER PRIMARY KEY, origin TEXT NOT NULL CHECK (origin IN ('map', 'drive')),
            drive_id INTEGER NOT NULL REFERENCES drives(id), category TEXT NOT NULL,
            x REAL, y REAL, z REAL, sigma_m REAL, width_m REAL, height_m REAL,
            tentative INTEGER NOT NULL, views INTEGER NOT NULL, survey_views INTEGER NOT NULL DEFAULT 0,
            embedding BLOB, status TEXT NOT NULL, confidence REAL NOT NULL,
            n_same INTEGER NOT NULL DEFAULT 0, n_changed INTEGER NOT NULL DEFAULT 0,
            n_missed INTEGER NOT NULL DEFAULT 0, n_appeared INTEGER NOT NULL DEFAULT 0,
            updated_drive_id INTEGER REFERENCES drives(id))""",
        # the position and size ride along as auxiliary columns: the visible-landmark query needs no join
        """CREATE VIRTUAL TABLE landmark_rtree USING rtree(id, min_x, max_x, min_y, max_y, min_z, max_z,
            +x, +y, +z, +width_m, +height_m)""",
        # every detection associated with a landmark (survey keyframes: source 'map'; drives: 'drive')
        """CREATE TABLE observations(
            id INTEGER PRIMARY KEY, landmark_id INTEGER NOT NULL REFERENCES landmarks(id),
            drive_id INTEGER NOT NULL REFERENCES drives(id), source TEXT NOT NULL CHECK (source IN ('map', 'drive')),
            stamp_ns INTEGER NOT NULL, x1 REAL NOT NULL, y1 REAL NOT NULL, x2 REAL NOT NULL, y2 REAL NOT NULL,
            category TEXT NOT NULL, score REAL NOT NULL, kind TEXT NOT NULL, match_p REAL, change_distance REAL)""",
        """CREATE INDEX observations_landmark ON observations(landmark_id)""",
        """CREATE INDEX observations_stamp ON observations(stamp_ns)""",
        # evidence counts of one drive for one landmark (sums over drives decide the status)
        """CREATE TABLE evidence(
            landmark_id INTEGER NOT NULL REFERENCES landmarks(id), drive_id INTEGER NOT NULL REFERENCES drives(id),
            same INTEGER NOT NULL, changed INTEGER NOT NULL, missed INTEGER NOT NULL, appeared INTEGER NOT NULL,
            first_stamp_ns INTEGER, last_stamp_ns INTEGER, PRIMARY KEY (landmark_id, drive_id))""",
        # every status change of a landmark (creation included: old_status NULL)
        """CREATE TABLE events(
            id INTEGER PRIMARY KEY, landmark_id INTEGER NOT NULL REFERENCES landmarks(id),
            drive_id INTEGER NOT NULL REFERENCES drives(id), old_status TEXT, new_status TEXT NOT NULL,
            confidence REAL NOT NULL, first_stamp_ns INTEGER, last_stamp_ns INTEGER, created_utc TEXT NOT NULL)""",
        """CREATE INDEX events_landmark ON events(landmark_id)""",
    ],
    2: [
        # the model's encoding of each survey keyframe, made at build (``encodings``): update and fleet
        # read it instead of detecting again; one set per model and detection settings (model_key)
        """CREATE TABLE survey_encodings(
            drive_id INTEGER NOT NULL REFERENCES drives(id), model_key TEXT NOT NULL, stamp_ns INTEGER NOT NULL,
            digest TEXT NOT NULL, meta TEXT NOT NULL, data BLOB NOT NULL, PRIMARY KEY (model_key, stamp_ns))""",
    ],
    3: [
        # tentative survey landmarks (no position): the box of their keyframe rays from the camera to
        # tentative_ray_depth_m, so a drive / node reads only those near its path (rays.py)
        """CREATE VIRTUAL TABLE tentative_rtree USING rtree(id, min_x, max_x, min_y, max_y, min_z, max_z)""",
        f"""INSERT INTO meta(key, value) VALUES ('tentative_ray_depth_m', '{TENTATIVE_RAY_DEPTH_M:g}')""",
        # a landmark's survey observations in id order without reading its others (the capped read)
        """CREATE INDEX observations_landmark_source ON observations(landmark_id, source, id)""",
        index_tentative,
    ],
    4: [
        # the per-drive vote of a landmark's current status (``evidence.vote``: JSON {"reason", "votes":
        # [[drive id, that drive's status or ""], ...]}) and the reason of every status change; NULL before
        """ALTER TABLE landmarks ADD COLUMN decision TEXT""",
        """ALTER TABLE events ADD COLUMN reason TEXT""",
    ],
    5: [
        # two points per landmark: x, y, z is the reported position (the fitted 3D box's centre, or the
        # box-centre rays' point), assoc_x, assoc_y, assoc_z the box-centre rays' point that association,
        # projection and visibility compare with box centres (and the R*Tree's auxiliary columns hold);
        # a store before it had one point: it is both
        """ALTER TABLE landmarks ADD COLUMN assoc_x REAL""",
        """ALTER TABLE landmarks ADD COLUMN assoc_y REAL""",
        """ALTER TABLE landmarks ADD COLUMN assoc_z REAL""",
        """UPDATE landmarks SET assoc_x = x, assoc_y = y, assoc_z = z""",
        # per drive and landmark the views of its category the change net scored and the sum of their
        # clipped change log-odds (``evidence.score_change``); the landmark's totals beside n_same ...
        """ALTER TABLE evidence ADD COLUMN scored INTEGER NOT NULL DEFAULT 0""",
        """ALTER TABLE evidence ADD COLUMN logodds REAL NOT NULL DEFAULT 0""",
        """ALTER TABLE landmarks ADD COLUMN n_scored INTEGER NOT NULL DEFAULT 0""",
        """ALTER TABLE landmarks ADD COLUMN logodds REAL NOT NULL DEFAULT 0""",
        backfill_scores,
    ],
}
TABLES = ("meta", "drives", "keyframes", "landmarks", "landmark_rtree", "observations", "evidence", "events",
          "survey_encodings", "tentative_rtree")


def migrate(con: sqlite3.Connection, path: str) -> None:
    """Bring a store (new and empty, or older) to ``SCHEMA_VERSION``; ValueError for foreign or newer files."""
    app = con.execute("PRAGMA application_id").fetchone()[0]
    version = con.execute("PRAGMA user_version").fetchone()[0]
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if app != APPLICATION_ID:
        if app != 0 or tables:
            raise ValueError(f"{path}: not an objcd map store (a foreign SQLite database"
                             + (f" with tables {', '.join(sorted(tables)[:5])}" if tables else "") + ")")
    if version > SCHEMA_VERSION:
        raise ValueError(f"{path}: map store schema version {version} is newer than this objcd's "
                         f"({SCHEMA_VERSION}); update objcd_ros")
    if version == SCHEMA_VERSION:
        return
    con.execute("BEGIN IMMEDIATE")
    try:
        version = con.execute("PRAGMA user_version").fetchone()[0]  # again: another process may have migrated it
        for v in range(version + 1, SCHEMA_VERSION + 1):
            for step in MIGRATIONS[v]:
                step(con) if callable(step) else con.execute(step)
        con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        con.execute("COMMIT")
    except BaseException:
        con.execute("ROLLBACK")
        raise
