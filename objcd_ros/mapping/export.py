"""Map store exports: JSON Lines records (``iter_records``), GeoJSON and CSV.

A record (one landmark): ``id`` (str), ``category``, ``position`` ([x, y, z] in the
map frame, m; None while tentative), ``status`` (UNCHANGED / CHANGED / APPEARED /
DISAPPEARED / UNOBSERVED), ``confidence`` in [0, 1], ``observations`` (every
detection associated with it: ``source`` "map" | "drive", ``stamp_ns``, ``box``
[x1, y1, x2, y2] pixels of that image, ``category``, and ``kind``: survey / same /
changed / appeared; ``change_p``: the change net's score of a drive view (its probability, or its
distance with a ``change_score: distance`` model), None
unscored), ``evidence`` (same, changed, missed, appeared summed over the drives; ``scored``:
views the change net scored, ``logodds``: the sum of their clipped change log-odds), ``origin`` (map | drive), ``tentative``, ``sigma_m``, ``size_m`` [w, h],
``views``, ``survey_views``, ``drives`` (drives with evidence for it).
"""
from __future__ import annotations

import csv
import json
from typing import IO, Any, Dict, Iterator

from .store import open_store

CSV_COLUMNS = ("id", "category", "status", "confidence", "x", "y", "z", "sigma_m", "width_m", "height_m", "origin",
               "tentative", "views", "survey_views", "same", "changed", "missed", "appeared", "scored", "logodds",
               "observations", "drives")


def iter_records(db_path: str) -> Iterator[Dict[str, Any]]:
    """The jsonl export records of a map store, one per landmark, by id."""
    store = open_store(db_path)
    try:
        con = store.con
        obs: Dict[int, list] = {}
        for lid, src, s, x1, y1, x2, y2, cat, kind, p in con.execute(
                "SELECT landmark_id, source, stamp_ns, x1, y1, x2, y2, category, kind, change_distance FROM"
                " observations ORDER BY landmark_id, stamp_ns, id"):
            obs.setdefault(lid, []).append({"source": src, "stamp_ns": int(s), "box": [x1, y1, x2, y2],
                                            "category": cat, "kind": kind,
                                            "change_p": None if p is None else float(p)})
        drives = dict(con.execute("SELECT landmark_id, COUNT(*) FROM evidence GROUP BY landmark_id").fetchall())
        for (i, origin, cat, x, y, z, sig, w, h, tent, views, sv, status, conf, s, c, m, a, ns, lo) in con.execute(
                "SELECT id, origin, category, x, y, z, sigma_m, width_m, height_m, tentative, views, survey_views,"
                " status, confidence, n_same, n_changed, n_missed, n_appeared, n_scored, logodds FROM landmarks"
                " ORDER BY id"):
            yield {"id": str(i), "category": cat, "position": None if x is None else [x, y, z], "status": status,
                   "confidence": float(conf), "observations": obs.get(i, []),
                   "evidence": {"same": s, "changed": c, "missed": m, "appeared": a, "scored": int(ns),
                                "logodds": round(float(lo), 6)}, "origin": origin,
                   "tentative": bool(tent), "sigma_m": sig, "size_m": [w, h], "views": views, "survey_views": sv,
                   "drives": int(drives.get(i, 0))}
    finally:
        store.close()


def write_jsonl(db_path: str, out: IO[str]) -> int:
    n = 0
    for rec in iter_records(db_path):
        out.write(json.dumps(rec, separators=(",", ":")) + "\n")
        n += 1
    return n


def write_geojson(db_path: str, out: IO[str]) -> int:
    """A FeatureCollection: a Point (x, y in the local map frame, m) per positioned landmark, geometry
    null for tentative ones; z and the rest in properties."""
    feats = []
    for rec in iter_records(db_path):
        pos = rec["position"]
        props = {k: v for k, v in rec.items() if k not in ("position", "observations")}
        props["z"] = None if pos is None else pos[2]
        props["observations"] = len(rec["observations"])
        feats.append({"type": "Feature", "id": rec["id"],
                      "geometry": None if pos is None else {"type": "Point", "coordinates": pos[:2]},
                      "properties": props})
    json.dump({"type": "FeatureCollection", "name": "objcd map landmarks",
               "crs_note": "local Cartesian map frame (the poses' frame, metres), not WGS 84 longitude/latitude",
               "features": feats}, out, indent=1)
    out.write("\n")
    return len(feats)


def write_csv(db_path: str, out: IO[str]) -> int:
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    n = 0
    for rec in iter_records(db_path):
        pos = rec["position"] or [None, None, None]
        ev = rec["evidence"]
        w.writerow([rec["id"], rec["category"], rec["status"], rec["confidence"], *pos, rec["sigma_m"],
                    *rec["size_m"], rec["origin"], int(rec["tentative"]), rec["views"], rec["survey_views"],
                    ev["same"], ev["changed"], ev["missed"], ev["appeared"], ev["scored"], ev["logodds"],
                    len(rec["observations"]), rec["drives"]])
        n += 1
    return n


WRITERS = {"jsonl": write_jsonl, "geojson": write_geojson, "csv": write_csv}


def export(db_path: str, fmt: str, out: IO[str]) -> int:
    """Write the store in ``fmt`` (jsonl | geojson | csv); returns the landmark count."""
    if fmt not in WRITERS:
        raise ValueError(f"--format must be one of {', '.join(WRITERS)}, got {fmt!r}")
    return WRITERS[fmt](db_path, out)


__all__ = ["CSV_COLUMNS", "export", "iter_records", "write_csv", "write_geojson", "write_jsonl"]
