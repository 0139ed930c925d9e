"""MAP.db: the object map in SQLite (stdlib ``sqlite3``, WAL, an R*Tree on positions).

``MapStore(path)`` opens (``create=True``: creates) a store, checks that it is an objcd
map and migrates it (``schema``). Writes happen in one ``BEGIN IMMEDIATE`` transaction
per bag (``transaction()``): the survey at build, each drive at update. A busy store
is waited for (``busy_timeout``), so two updates of one store both land, one after
the other; any error inside (a full disk included) rolls the whole bag back and the
store is as it was. Every problem opening the file is a ``ValueError`` with one line.

``open_store(spec)`` is the one way in: a path opens this SQLite store (the default, one
file), a ``postgresql://`` URL the PostgreSQL backend (``pg_store.PgMapStore``, same
schema and semantics; psycopg is imported only then). All SQL here is written once, in
``?``-placeholder form that both backends run; ids of drives and landmarks are assigned
as MAX(id) + 1 inside the (serialised) write transaction, so both backends number alike.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import json
import sqlite3
import sys
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from .evidence import Counts, Landmark, Observation
from .schema import (MAX_DRIVE_VOTES, MAX_SURVEY_OBS, OLDER_DRIVES, TABLES, TENTATIVE_RAY_DEPTH_M, migrate,
                     missing_columns, SCHEMA_VERSION)

BUSY_TIMEOUT_MS = 120_000


def tentative_extent(rows: Sequence[Sequence[Any]], keyframes: Dict[int, Tuple[Any, Any]], depth_m: float
                     ) -> Optional[Tuple[float, float, float, float, float, float]]:
    """(min_x, max_x, min_y, max_y, min_z, max_z) of a tentative landmark's keyframe rays
    (``rays.ray_extent``) from its survey observations ``rows`` ((stamp_ns, x1, y1, x2, y2)) and the
    keyframes {stamp_ns: (K, T_map_cam)} (arrays or their JSON text); None without a posed one."""
    from .rays import ray_extent

    def arr(a: Any) -> np.ndarray:
        return np.array(json.loads(a) if isinstance(a, str) else a, np.float64)

    boxes, poses = [], []
    for stamp, *box in rows:
        kf = keyframes.get(int(stamp))
        if kf is None:
            continue
        K, T = arr(kf[0]), arr(kf[1])
        if K.shape != (3, 3) or T.shape != (4, 4) or not (np.all(np.isfinite(K)) and np.all(np.isfinite(T))):
            continue
        boxes.append([float(v) for v in box])
        poses.append((K, T))
    ext = ray_extent(boxes, poses, depth_m)
    if ext is None or not (np.all(np.isfinite(ext[0])) and np.all(np.isfinite(ext[1]))):
        return None
    lo, hi = ext
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(lo[2]), float(hi[2]))


def index_boxes(lms: Sequence[Landmark]) -> Tuple[np.ndarray, np.ndarray]:
    """(lo, hi), (N, 3) each, of positioned landmarks' index boxes: both points (association ``X``, reported
    ``position``) +- half the largest metric side, at least 0.1 m (the store's R*Tree, ``HeldLandmarks``)."""
    X = np.array([lm.X for lm in lms], np.float64).reshape(-1, 3)
    P = np.array([lm.position for lm in lms], np.float64).reshape(-1, 3)
    r = np.maximum(0.1, 0.5 * np.array([np.max(lm.size_m) for lm in lms], np.float64)).reshape(-1, 1)
    return np.minimum(X, P) - r, np.maximum(X, P) + r


def index_box(lm: Landmark) -> Tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of one positioned landmark's index box (``index_boxes``)."""
    lo, hi = index_boxes([lm])
    return lo[0], hi[0]


def is_url(spec: str) -> bool:
    """A PostgreSQL URL (``postgresql://...`` / ``postgres://...``) rather than a SQLite path."""
    return str(spec).startswith(("postgresql://", "postgres://"))


def open_store(spec: str, create: bool = False) -> "MapStore":
    """The map store at ``spec``: a SQLite path (default) or a PostgreSQL URL."""
    if is_url(spec):
        from .pg_store import PgMapStore

        return PgMapStore(str(spec), create=create)
    return MapStore(str(spec), create=create)


def display(spec: str) -> str:
    """``spec`` for messages (a URL without its password)."""
    if is_url(spec):
        from .pg_store import redact

        return redact(str(spec))
    return str(spec)


def store_exists(spec: str) -> bool:
    """Whether ``spec`` already holds something (a file; a database with an objcd map)."""
    if is_url(spec):
        from .pg_store import map_exists

        return map_exists(str(spec))
    return Path(spec).exists()


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class MapStore:
    """One connection to a map store (not shared between threads): SQLite here; the PostgreSQL
    backend subclasses it and keeps every method's SQL."""

    #: the errors of this backend's driver (the CLI prints them as one line)
    errors: Tuple[type, ...] = (sqlite3.Error,)
    #: landmarks whose survey observations were cut at ``MAX_SURVEY_OBS`` (``landmarks``), and where
    #: that is said (one line per read; stderr unless the caller sets it)
    survey_obs_capped: int = 0
    warn: Any = staticmethod(lambda text: print(text, file=sys.stderr))

    def __init__(self, path: str, create: bool = False, busy_timeout_ms: int = BUSY_TIMEOUT_MS) -> None:
        self.path = str(path)
        p = Path(path)
        if create and p.exists():
            raise ValueError(f"{path} exists already; give a new map store path")
        if not create and not p.is_file():
            raise FileNotFoundError(f"{path}: no such map store")
        try:
            self.con = sqlite3.connect(self.path, timeout=busy_timeout_ms / 1000, isolation_level=None)
            self.con.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
            self.con.execute("PRAGMA foreign_keys = ON")
            mode = self.con.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise ValueError(f"{path}: cannot switch the map store to WAL (journal mode {mode})")
            migrate(self.con, self.path)
            self.con.execute("PRAGMA synchronous = NORMAL")
            self.con.execute("PRAGMA cache_size = -65536")  # 64 MiB of pages: R*Tree nodes stay in memory
            self._check()
        except sqlite3.DatabaseError as exc:
            self._close_quietly()
            raise ValueError(f"{path}: not a usable map store ({exc})") from None
        except ValueError:
            self._close_quietly()
            raise

    def _close_quietly(self) -> None:
        con = getattr(self, "con", None)
        if con is not None:
            with contextlib.suppress(sqlite3.Error):
                con.close()

    def _check(self) -> None:
        have = {r[0] for r in self.con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        missing = [t for t in TABLES if t not in have]
        if missing:
            raise ValueError(f"{self.path}: damaged map store (missing tables {', '.join(missing)})")
        cols = missing_columns(lambda t: {r[1] for r in self.con.execute(f"PRAGMA table_info({t})")})
        if cols:
            raise ValueError(f"{self.path}: map store of schema {SCHEMA_VERSION} without columns {', '.join(cols)} "
                             "(written by a development build?); rebuild it with objcd map build")

    def close(self) -> None:
        self.con.close()

    def discard(self) -> None:
        """Remove a store that was just created and could not be filled (``create=True`` only)."""
        self.close()
        for suffix in ("", "-wal", "-shm"):
            Path(self.path + suffix).unlink(missing_ok=True)

    @staticmethod
    def next_id(con: sqlite3.Connection, table: str) -> int:
        """The id a new row of ``table`` gets (inside the write transaction, which is serialised)."""
        return int(con.execute(f"SELECT COALESCE(MAX(id), 0) + 1 FROM {table}").fetchone()[0])

    def __enter__(self) -> "MapStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; rolled back on any error (the error goes on as a ValueError
        naming the store when it is SQLite's)."""
        con = self.con
        con.execute("BEGIN IMMEDIATE")
        try:
            yield con
            con.execute("COMMIT")
        except BaseException as exc:
            with contextlib.suppress(sqlite3.Error):
                con.execute("ROLLBACK")
            if isinstance(exc, sqlite3.OperationalError) and "full" in str(exc).lower():
                raise ValueError(f"{self.path}: disk full ({exc}); the update was rolled back, the store "
                                 f"is unchanged") from None
            if isinstance(exc, sqlite3.DatabaseError):
                raise ValueError(f"{self.path}: {exc}; the update was rolled back") from None
            raise

    # ------------------------------------------------------------------ drives and keyframes
    def drive_id(self, fingerprint: str) -> Optional[int]:
        r = self.con.execute("SELECT id FROM drives WHERE fingerprint = ?", (fingerprint,)).fetchone()
        return None if r is None else int(r[0])

    def add_drive(self, con: sqlite3.Connection, kind: str, bag: str, fingerprint: str, stamps: Sequence[int],
                  frames: int, used: int, stats: dict) -> int:
        did = self.next_id(con, "drives")
        con.execute(
            "INSERT INTO drives(id, kind, bag, fingerprint, first_stamp_ns, last_stamp_ns, frames, used_frames, stats,"
            " created_utc) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (did, kind, bag, fingerprint, min(stamps) if stamps else None, max(stamps) if stamps else None, frames, used,
             json.dumps(stats, sort_keys=True), utc_now()))
        return did

    def survey(self) -> Optional[Tuple[int, str]]:
        """(drive id, bag path) of the survey."""
        r = self.con.execute("SELECT id, bag FROM drives WHERE kind = 'survey' ORDER BY id LIMIT 1").fetchone()
        return None if r is None else (int(r[0]), str(r[1]))

    def add_keyframe(self, con: sqlite3.Connection, drive_id: int, stamp_ns: int, frame_id: str,
                     size: Tuple[int, int], K: np.ndarray, T: np.ndarray) -> None:
        con.execute("INSERT INTO keyframes(drive_id, stamp_ns, frame_id, width, height, K, T_map_cam) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?)", (drive_id, int(stamp_ns), frame_id, int(size[1]), int(size[0]),
                                                     json.dumps(np.asarray(K).tolist()),
                                                     json.dumps(np.asarray(T).tolist())))

    def keyframes(self) -> List[Tuple[int, str, Tuple[int, int], np.ndarray, np.ndarray]]:
        """(stamp_ns, frame_id, (h, w), K, T_map_cam) of the survey keyframes, by stamp."""
        return [(int(s), f, (int(h), int(w)), np.array(json.loads(k)), np.array(json.loads(t)))
                for s, f, w, h, k, t in self.con.execute(
                    "SELECT stamp_ns, frame_id, width, height, K, T_map_cam FROM keyframes ORDER BY stamp_ns")]

    def add_survey_encodings(self, con: sqlite3.Connection, drive_id: int, model_key: str,
                             rows: Sequence[Any]) -> None:
        """Survey keyframe encodings (``encodings.EncodingRow``) made with ``model_key``; a keyframe
        already stored for that key is kept."""
        con.executemany("INSERT INTO survey_encodings(drive_id, model_key, stamp_ns, digest, meta, data) "
                        "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (model_key, stamp_ns) DO NOTHING",
                        [(drive_id, model_key, int(r.stamp_ns), r.digest, r.meta, bytes(r.data)) for r in rows])

    def survey_encodings(self, model_key: str, max_bytes: int, max_meta: int) -> Tuple[Dict[int, Any], int]:
        """({stamp_ns: EncodingRow} of the survey encodings made with ``model_key``, how many were
        left unread for being longer than ``max_bytes`` / ``max_meta``): sizes are asked first, so a
        hostile store cannot make this read more."""
        from .encodings import EncodingRow

        sizes = self.con.execute("SELECT stamp_ns, length(data), length(meta) FROM survey_encodings "
                                 "WHERE model_key = ? ORDER BY stamp_ns", (model_key,)).fetchall()
        out, big = {}, 0
        for stamp, n, m in sizes:
            if int(n or 0) > max_bytes or int(m or 0) > max_meta:
                big += 1
                continue
            r = self.con.execute("SELECT digest, meta, data FROM survey_encodings WHERE model_key = ? AND "
                                 "stamp_ns = ?", (model_key, int(stamp))).fetchone()
            if r is not None and isinstance(r[1], str) and isinstance(r[2], (bytes, memoryview)):
                out[int(stamp)] = EncodingRow(int(stamp), str(r[0]), r[1], bytes(r[2]))
        return out, big

    def survey_encoding_keys(self) -> int:
        """How many models / settings the store holds survey encodings for."""
        return int(self.con.execute("SELECT COUNT(DISTINCT model_key) FROM survey_encodings").fetchone()[0])

    # ------------------------------------------------------------------ landmarks
    def insert_landmark(self, con: sqlite3.Connection, lm: Landmark, drive_id: int) -> int:
        """A new landmark row (x, y, z its reported ``position``, assoc_x.. its association point ``X``)
        and its index entry; sets and returns ``lm.id``."""
        X, P = lm.X, lm.position
        emb = None if lm.emb is None else np.asarray(lm.emb, np.float32).tobytes()
        sig = None if not np.isfinite(lm.sigma_m) else float(lm.sigma_m)
        lm.id = self.next_id(con, "landmarks")
        xyz = lambda v: (None,) * 3 if v is None else tuple(float(c) for c in v)  # noqa: E731
        con.execute(
            "INSERT INTO landmarks(id, origin, drive_id, category, x, y, z, sigma_m, width_m, height_m, tentative, views,"
            " survey_views, embedding, status, confidence, updated_drive_id, assoc_x, assoc_y, assoc_z)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (lm.id, lm.origin, drive_id, lm.category, *xyz(P), sig, float(lm.size_m[0]), float(lm.size_m[1]),
             int(X is None), int(lm.views), int(lm.survey_views), emb, lm.status, float(lm.confidence), drive_id,
             *xyz(X)))
        self.index(con, lm)
        return lm.id

    def index(self, con: sqlite3.Connection, lm: Landmark) -> None:
        """(Re)place a landmark's R*Tree box: its two points (``X``, ``position``) +- half its largest side
        (at least 0.1 m), the association point ``X`` and its size as the auxiliary columns (what visibility
        projects); a tentative survey landmark's box of its keyframe rays in ``tentative_rtree``
        (``tentative_extent``)."""
        con.execute("DELETE FROM landmark_rtree WHERE id = ?", (lm.id,))
        con.execute("DELETE FROM tentative_rtree WHERE id = ?", (lm.id,))
        if lm.X is None:
            obs = [o for o in lm.observations if o.source == "map"][:MAX_SURVEY_OBS]
            stamps = sorted({int(o.stamp_ns) for o in obs})
            kfs: Dict[int, Tuple[Any, Any]] = {}
            for k in range(0, len(stamps), 500):
                part = stamps[k:k + 500]
                kfs.update({int(st): (kk, t) for st, kk, t in con.execute(
                    f"SELECT stamp_ns, K, T_map_cam FROM keyframes WHERE stamp_ns IN ({','.join('?' * len(part))})",
                    part)})
            ext = tentative_extent([(o.stamp_ns, *o.box) for o in obs], kfs, TENTATIVE_RAY_DEPTH_M)
            if lm.origin == "map" and ext is not None:
                con.execute("INSERT INTO tentative_rtree VALUES (?, ?, ?, ?, ?, ?, ?)", (lm.id, *ext))
            return
        lo, hi = index_box(lm)
        x, y, z = (float(v) for v in lm.X)
        con.execute("INSERT INTO landmark_rtree VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (lm.id, lo[0], hi[0], lo[1], hi[1], lo[2], hi[2], x, y, z, float(lm.size_m[0]),
                     float(lm.size_m[1])))

    def add_observations(self, con: sqlite3.Connection, landmark_id: int, drive_id: int,
                         obs: Sequence[Observation]) -> None:
        con.executemany(
            "INSERT INTO observations(landmark_id, drive_id, source, stamp_ns, x1, y1, x2, y2, category, score, kind,"
            " match_p, change_distance) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [(landmark_id, drive_id, o.source, int(o.stamp_ns), *(float(v) for v in o.box), o.category,
              float(o.score), o.kind, o.match_p, o.change_distance) for o in obs])

    def add_event(self, con: sqlite3.Connection, landmark_id: int, drive_id: int, old: Optional[str], new: str,
                  confidence: float, stamps: Tuple[Optional[int], Optional[int]], reason: Optional[str] = None) -> None:
        con.execute("INSERT INTO events(landmark_id, drive_id, old_status, new_status, confidence, first_stamp_ns,"
                    " last_stamp_ns, created_utc, reason) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (landmark_id, drive_id, old, new, float(confidence), stamps[0], stamps[1], utc_now(), reason))

    def set_decision(self, con: sqlite3.Connection, landmark_id: int, drive_id: int, verdict: Any) -> None:
        """A landmark's evidence totals, status and confidence from ``verdict`` (``evidence.vote``), its
        per-drive votes and reason in ``decision`` (JSON), ``updated_drive_id`` = ``drive_id``."""
        t = verdict.total
        decision = json.dumps({"reason": verdict.reason, "votes": [[int(d), s] for d, s in verdict.votes],
                               "score_votes": [[int(d), s] for d, s in verdict.score_votes]})
        con.execute("UPDATE landmarks SET n_same = ?, n_changed = ?, n_missed = ?, n_appeared = ?, n_scored = ?,"
                    " logodds = ?, status = ?, confidence = ?, updated_drive_id = ?, decision = ? WHERE id = ?",
                    (t.same, t.changed, t.missed, t.appeared, t.scored, float(t.logodds), verdict.status,
                     float(verdict.confidence), drive_id, decision, landmark_id))

    def decision(self, landmark_id: int) -> Optional[Dict[str, Any]]:
        """The stored per-drive vote of a landmark's status ({"reason", "votes", "score_votes"}: the last []
        before schema 5), None before schema 4 or a drive; a row that is not that JSON reads as
        {"reason": "unreadable decision", "votes": [], "score_votes": []}."""
        r = self.con.execute("SELECT length(decision), substr(decision, 1, 1000000) FROM landmarks WHERE id = ?",
                             (int(landmark_id),)).fetchone()  # a hostile row is not read whole
        if r is None or r[1] is None:
            return None
        if int(r[0]) > 1_000_000:
            return {"reason": f"unreadable decision ({int(r[0])} characters)", "votes": [], "score_votes": []}
        try:
            d = json.loads(str(r[1]))
            votes = [(int(v[0]), str(v[1])) for v in d["votes"]]
            score_votes = [(int(v[0]), str(v[1])) for v in d.get("score_votes", [])]
            return {"reason": str(d["reason"]), "votes": votes, "score_votes": score_votes}
        except (ValueError, TypeError, KeyError, IndexError, AttributeError):
            return {"reason": "unreadable decision", "votes": [], "score_votes": []}

    def box_where(self, lo: np.ndarray, hi: np.ndarray) -> Tuple[str, tuple]:
        """(SQL condition on ``landmark_rtree r``, parameters): its box meets [lo, hi] (the R*Tree here)."""
        return ("r.max_x >= ? AND r.min_x <= ? AND r.max_y >= ? AND r.min_y <= ? AND r.max_z >= ? AND r.min_z <= ?",
                (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(lo[2]), float(hi[2])))

    def ids_in_box(self, lo: np.ndarray, hi: np.ndarray) -> List[int]:
        """Ids of the positioned landmarks whose R*Tree box meets [lo, hi], by id."""
        where, args = self.box_where(lo, hi)
        return [int(r[0]) for r in self.con.execute(f"SELECT r.id FROM landmark_rtree r WHERE {where} ORDER BY r.id",
                                                    args)]

    def positions_in_box(self, lo: np.ndarray, hi: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids (N,), positions (N, 3), sizes (N, 2)) of the landmarks whose R*Tree box meets [lo, hi]:
        the index alone (position and size are its auxiliary columns; the visible-landmark query)."""
        where, args = self.box_where(lo, hi)
        rows = self.con.execute(
            f"SELECT r.id, r.x, r.y, r.z, r.width_m, r.height_m FROM landmark_rtree r WHERE {where} ORDER BY r.id",
            args).fetchall()
        a = np.array(rows, np.float64).reshape(-1, 6)
        return a[:, 0].astype(np.int64), a[:, 1:4], a[:, 4:6]

    def tentative_depth(self) -> float:
        """Depth (m) the tentative landmarks' index boxes span along their rays (0: no index)."""
        r = self.con.execute("SELECT value FROM meta WHERE key = 'tentative_ray_depth_m'").fetchone()
        try:
            return float(r[0]) if r is not None else 0.0
        except (TypeError, ValueError):
            return 0.0

    def tentative_ids(self) -> List[int]:
        """Ids of every tentative survey landmark (no position: not in the R*Tree), by id."""
        return [int(r[0]) for r in self.con.execute(
            "SELECT id FROM landmarks WHERE origin = 'map' AND x IS NULL ORDER BY id")]

    def tentative_ids_in_box(self, lo: np.ndarray, hi: np.ndarray) -> List[int]:
        """Ids of the tentative survey landmarks whose ray box (``tentative_rtree``) meets [lo, hi], by id."""
        where, args = self.box_where(lo, hi)
        return [int(r[0]) for r in self.con.execute(
            f"SELECT r.id FROM tentative_rtree r WHERE {where} ORDER BY r.id", args)]

    def boxes_in_box(self, lo: np.ndarray, hi: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(ids (N,), bounds (N, 6): min_x, max_x, min_y, max_y, min_z, max_z) of the R*Tree boxes that
        meet [lo, hi]: the index's nodes alone (no position read)."""
        where, args = self.box_where(lo, hi)
        rows = self.con.execute(f"SELECT r.id, r.min_x, r.max_x, r.min_y, r.max_y, r.min_z, r.max_z "
                                f"FROM landmark_rtree r WHERE {where}", args).fetchall()
        a = np.array(rows, np.float64).reshape(-1, 7)
        return a[:, 0].astype(np.int64), a[:, 1:]

    #: where ``positions`` reads the R*Tree's auxiliary columns by id: SQLite keeps them in the R*Tree's
    #: ``%_rowid`` shadow table (a0.. in declaration order; compact rows that stay cached, where the
    #: ``landmarks`` rows, embeddings and all, are ten times larger and read cold)
    _POSITIONS = "SELECT rowid, a0, a1, a2, a3, a4 FROM landmark_rtree_rowid WHERE rowid IN ({}) ORDER BY rowid"

    def positions(self, ids: Sequence[int]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids (N,), positions (N, 3), sizes (N, 2)) of the landmarks among ``ids`` in the R*Tree (its
        auxiliary columns: what ``positions_in_box`` reads), by id."""
        ids = sorted(int(i) for i in ids)
        rows: List[tuple] = []
        for k in range(0, len(ids), 500):
            part = ids[k:k + 500]
            rows += self.con.execute(self._POSITIONS.format(",".join("?" * len(part))), part).fetchall()
        a = np.array(rows, np.float64).reshape(-1, 6)
        return a[:, 0].astype(np.int64), a[:, 1:4], a[:, 4:6]

    _COLS = ("id, origin, category, x, y, z, sigma_m, width_m, height_m, views, survey_views, embedding, status,"
             " confidence, n_same, n_changed, n_missed, n_appeared, n_scored, logodds, assoc_x, assoc_y, assoc_z")

    def _landmark(self, r: tuple) -> Landmark:
        (i, origin, cat, x, y, z, sig, w, h, views, sv, emb, status, conf, s, c, m, a, ns, lo, ax, ay, az) = r
        P = None if x is None else np.array([x, y, z], np.float64)
        X = P if ax is None or P is None else np.array([ax, ay, az], np.float64)
        return Landmark(category=cat, X=X, centre=None if X is P or np.array_equal(X, P) else P,
                        size_m=np.array([w, h], np.float64), sigma_m=float("inf") if sig is None else float(sig),
                        emb=None if emb is None else np.frombuffer(emb, np.float32).astype(np.float64),
                        origin=origin, id=int(i), views=int(views), survey_views=int(sv), status=status,
                        confidence=float(conf), counts=Counts(int(s), int(c), int(m), int(a), int(ns), float(lo)))

    def landmarks(self, ids: Optional[Sequence[int]] = None, with_survey_obs: bool = False) -> List[Landmark]:
        """Landmarks by id (all when None), optionally with their survey observations."""
        if ids is None:
            rows = self.con.execute(f"SELECT {self._COLS} FROM landmarks ORDER BY id").fetchall()
        else:
            rows = []
            ids = list(ids)
            for k in range(0, len(ids), 500):
                part = ids[k:k + 500]
                rows += self.con.execute(f"SELECT {self._COLS} FROM landmarks WHERE id IN "
                                         f"({','.join('?' * len(part))}) ORDER BY id", part).fetchall()
        out = [self._landmark(r) for r in rows]
        if out:
            per = self.drive_evidence([lm.id for lm in out])
            for lm in out:
                lm.drive_counts = per.get(lm.id, [])
        if with_survey_obs and out:
            self._survey_obs(out)
        return out

    def drive_evidence(self, ids: Sequence[int]) -> Dict[int, List[Tuple[int, Counts]]]:
        """Per landmark id its evidence rows, (drive id, counts) by drive id (what ``evidence.vote`` takes):
        those of its latest ``MAX_DRIVE_VOTES`` drives, the older ones summed in SQL into one row of drive
        id ``OLDER_DRIVES`` (at most MAX_DRIVE_VOTES + 1 rows per landmark are read)."""
        out: Dict[int, List[Tuple[int, Counts]]] = {}
        ids = [int(i) for i in ids]
        for k in range(0, len(ids), 500):
            part = ids[k:k + 500]
            for lid, did, s, c, m, a, ns, lo in self.con.execute(
                    f"SELECT landmark_id, d, SUM(same), SUM(changed), SUM(missed), SUM(appeared), SUM(scored),"
                    f" SUM(logodds) FROM"
                    f" (SELECT landmark_id, CASE WHEN ROW_NUMBER() OVER (PARTITION BY landmark_id ORDER BY drive_id"
                    f" DESC) <= {int(MAX_DRIVE_VOTES)} THEN drive_id ELSE {int(OLDER_DRIVES)} END AS d, same, changed,"
                    f" missed, appeared, scored, logodds FROM evidence WHERE landmark_id IN"
                    f" ({','.join('?' * len(part))})) AS per_drive GROUP BY landmark_id, d ORDER BY landmark_id, d",
                    part):
                out.setdefault(int(lid), []).append((int(did), Counts(int(s), int(c), int(m), int(a), int(ns),
                                                                      float(lo))))
        return out

    def _survey_obs(self, lms: List[Landmark]) -> None:
        """Each landmark's survey observations, at most ``MAX_SURVEY_OBS`` (its first by id): the cut is
        found in SQL (the id of its (MAX + 1)-th, through the (landmark, source, id) index), so a
        landmark with millions of rows costs no more to read than one with MAX. The landmarks cut are
        counted (``survey_obs_capped``) and said in one line (``warn``)."""
        by_id = {lm.id: lm for lm in lms}
        capped = []
        for k in range(0, len(lms), 500):
            part = [lm.id for lm in lms[k:k + 500]]
            marks = ",".join("?" * len(part))
            over = {int(r[0]) for r in self.con.execute(
                f"SELECT l.id, (SELECT o.id FROM observations o WHERE o.landmark_id = l.id AND o.source = 'map'"
                f" ORDER BY o.id LIMIT 1 OFFSET ?) AS cut FROM landmarks l WHERE l.id IN ({marks})",
                [MAX_SURVEY_OBS, *part]) if r[1] is not None}
            few = [i for i in part if i not in over]
            cols = "landmark_id, stamp_ns, x1, y1, x2, y2, category, score FROM observations"
            rows = list(self.con.execute(f"SELECT {cols} WHERE source = 'map' AND landmark_id IN "
                                         f"({','.join('?' * len(few))}) ORDER BY id", few)) if few else []
            for lid in sorted(over):
                rows += self.con.execute(f"SELECT {cols} WHERE landmark_id = ? AND source = 'map' ORDER BY id "
                                         f"LIMIT ?", (lid, MAX_SURVEY_OBS)).fetchall()
            capped += sorted(over)
            for lid, s, x1, y1, x2, y2, cat, sc in rows:
                by_id[lid].observations.append(Observation("map", int(s), (x1, y1, x2, y2), cat, float(sc)))
        if capped:
            self.survey_obs_capped += len(capped)
            self.warn(f"{self.path}: {len(capped)} landmarks have more than {MAX_SURVEY_OBS} survey observations "
                      f"(landmark {capped[0]} first): the first {MAX_SURVEY_OBS} of each are read")

    def counts(self) -> Dict[str, int]:
        """Rows per table (for summaries and tests)."""
        return {t: int(self.con.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]) for t in TABLES}
