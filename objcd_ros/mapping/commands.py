"""``objcd map``: build, update, show, history, export (and more from SUBCOMMAND_REGISTRARS).

Exit codes: 0 ok; 1 a bad file or value (one line, from ``objcd``'s handler or here);
2 a map bag landmarks cannot be built from (no poses / camera_info) or bad usage.
"""
from __future__ import annotations

import argparse
import sqlite3
import sys
from typing import Any, Callable, Dict, List, Tuple

from ..cli_options import add_run_options


def _common(p: argparse.ArgumentParser) -> None:
    add_run_options(p, "change_node parameters (e.g. detection_source=external) and map thresholds "
                       "(e.g. track_gate=0.5, see docs/map.md)")


def _register_build(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build", help="landmarks from the posed keyframes of a map bag into a new MAP.db",
                       description="Detect every map keyframe, associate the detections across keyframes into "
                                   "physical landmarks by multi-view triangulation and write a new map store.")
    p.add_argument("map_bag", metavar="MAP_BAG", help="the survey bag: posed keyframes (image, camera_info, pose)")
    p.add_argument("-o", "--out", required=True, metavar="MAP.db",
                   help="the new map store (must not exist): a SQLite file, or a postgresql:// URL (docs/map.md)")
    _common(p)
    p.add_argument("--detections-topic", default="",
                   help="the map bag's Detection2DArray topic (detection_source external; or map_detections_topic)")
    p.set_defaults(func=_build)


def _register_update(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("update", help="fold drives into a map store (one transaction per drive, idempotent)",
                       description="Run each drive through the change pipeline against the survey keyframes, "
                                   "gather evidence per landmark and candidate new objects, and write the drive "
                                   "in one transaction (the same drive twice changes nothing).")
    p.add_argument("db", metavar="MAP.db", help="the map store (from objcd map build)")
    p.add_argument("drives", nargs="+", metavar="DRIVE_BAG", help="drive bags, applied in this order, one transaction each")
    _common(p)
    p.add_argument("--detections-topic", default="", help="the drive's external detections (as objcd replay)")
    p.add_argument("--map", default=None, metavar="MAP_BAG",
                   help="survey bag for the keyframes (default: the one MAP.db was built from)")
    p.set_defaults(func=_update)


def _register_views(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("show", help="counts per status and the confirmed changes of a map store")
    p.add_argument("db", metavar="MAP.db", help="the map store")
    p.set_defaults(func=_show)
    p = sub.add_parser("history", help="a landmark: its observations per drive and every status change")
    p.add_argument("db", metavar="MAP.db", help="the map store")
    p.add_argument("id", metavar="ID", help="a landmark id (objcd map show / export)")
    p.set_defaults(func=_history)
    p = sub.add_parser("export", help="landmarks as JSON Lines, GeoJSON or CSV")
    p.add_argument("db", metavar="MAP.db", help="the map store")
    p.add_argument("--format", choices=("jsonl", "geojson", "csv"), default="jsonl", help="output format (default jsonl)")
    p.add_argument("-o", "--out", default=None, help="output file (default stdout)")
    p.set_defaults(func=_export)


def _register_eval(sub: argparse._SubParsersAction) -> None:
    from .evaluate import add_eval_parser

    add_eval_parser(sub)


#: each adds subcommands to the ``objcd map`` group
SUBCOMMAND_REGISTRARS: List[Callable[[argparse._SubParsersAction], None]] = [
    _register_build, _register_update, _register_views, _register_eval,
]


def add_map_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``objcd map`` group with every registered subcommand."""
    p = subparsers.add_parser("map", help="the object map: landmarks, evidence over drives, one status per object",
                              description="The object map (docs/map.md): build it from a survey bag, update it "
                                          "with drives, inspect and export it.")
    sub = p.add_subparsers(dest="map_command", metavar="SUBCOMMAND", help="what to do with the map")
    for reg in SUBCOMMAND_REGISTRARS:
        reg(sub)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    return p


register = add_map_parser  # objcd_ros.cli's module protocol


# ---------------------------------------------------------------------- helpers
def _settings(args: argparse.Namespace, topic_param: str = "") -> Tuple[Dict[str, Any], Any]:
    from ..replay.commands import _parse_value
    from . import seams
    from .config import MapConfig, map_field, set_value
    from .map_params import load_map_params

    overrides: Dict[str, Any] = {}
    sets = []
    for item in args.set:
        if "=" not in item:
            raise ValueError(f"--set takes KEY=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        f = map_field(name)
        if f:
            sets.append((f, value))
        else:
            overrides[name] = _parse_value(value)
    if topic_param and getattr(args, "detections_topic", ""):
        overrides[topic_param] = args.detections_topic
    values = seams.load_params(args.params, overrides)
    cfg = load_map_params(values["map_params"]) if values.get("map_params") else MapConfig()  # then --set
    for f, value in sets:
        set_value(cfg, f, value)
    return values, cfg


def _threads() -> None:
    import os

    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "0")) or torch.get_num_threads())


def _guard(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """SQLite errors and unusable map bags as one line (exit 1 / 2), never a traceback."""
    def run(args: argparse.Namespace) -> int:
        from .build import MapInputError

        try:
            return fn(args)
        except MapInputError as exc:
            print(f"objcd map {args.map_command}: error: {exc}", file=sys.stderr)
            return 2
        except sqlite3.Error as exc:
            print(f"objcd map {args.map_command}: error: {getattr(args, 'db', '')}: {exc}", file=sys.stderr)
            return 1
    return run


# ---------------------------------------------------------------------- commands
@_guard
def _build(args: argparse.Namespace) -> int:
    from .build import build_map

    values, cfg = _settings(args, "map_detections_topic")
    _threads()
    summ = build_map(args.map_bag, args.out, values, cfg)
    print(summ.format(args.out))
    return 0


@_guard
def _update(args: argparse.Namespace) -> int:
    from .update import update_map

    values, cfg = drive_settings(args, args.db)
    out = update_map(args.db, args.drives, values, cfg, args.detections_topic, args.map, progress=not args.no_progress)
    for s in out:
        print(s.format())
    far = [s for s in out if s.outcome.startswith(("far", "no frame"))]
    if far:
        print(f"objcd map update: error: {len(far)} of {len(out)} drive(s) added nothing "
              f"({far[0].bag}: {far[0].outcome})", file=sys.stderr)
        return 1
    return 0


def drive_settings(args: argparse.Namespace, db: str) -> Tuple[Dict[str, Any], Any]:
    """(parameter values, MapConfig) for reading drives into the store at ``db`` (update, fleet): external
    detections need the drive's topic; the survey's topic comes from the store; torch threads set."""
    values, cfg = _settings(args)
    if values["detection_source"] == "external" and not args.detections_topic:
        raise ValueError("detection_source is external: give the drive's detections topic (--detections-topic)")
    if not values["map_detections_topic"] and values["detection_source"] == "external":
        values["map_detections_topic"] = _survey_topic(db)
    _threads()
    return values, cfg


def _survey_topic(db: str) -> str:
    import json

    from .store import open_store

    with open_store(db) as st:
        r = st.con.execute("SELECT stats FROM drives WHERE kind = 'survey' LIMIT 1").fetchone()
    return json.loads(r[0]).get("map_detections_topic", "") if r else ""


@_guard
def _show(args: argparse.Namespace) -> int:
    from .store import open_store

    with open_store(args.db) as st:
        con = st.con
        drives = con.execute("SELECT kind, COUNT(*) FROM drives GROUP BY kind ORDER BY kind").fetchall()
        per = con.execute("SELECT status, COUNT(*), SUM(tentative) FROM landmarks GROUP BY status "
                          "ORDER BY status").fetchall()
        changes = con.execute(
            "SELECT id, status, category, x, y, z, confidence, n_same, n_changed, n_missed, n_appeared, n_scored, logodds"
            " FROM landmarks"
            " WHERE status IN ('CHANGED', 'APPEARED', 'DISAPPEARED') ORDER BY status, id").fetchall()
    total = sum(n for _, n, _ in per)
    print(f"{args.db}: {total} landmarks; bags: " + ", ".join(f"{k} {n}" for k, n in drives))
    for status, n, tent in per:
        print(f"  {status:<12} {n}" + (f" ({tent} tentative)" if tent else ""))
    print(f"confirmed changes: {len(changes)}")
    for i, status, cat, x, y, z, conf, s, c, m, a, ns, lo in changes:
        where = "tentative (on its survey ray)" if x is None else f"at ({x:.1f}, {y:.1f}, {z:.1f})"
        scores = f", {ns} scored views, mean change log-odds {lo / ns:.2f}" if ns else ""
        print(f"  {i:>6} {status:<12} {cat:<14} {where} confidence {conf:.2f} "
              f"(same {s}, changed {c}, missed {m}, appeared {a}{scores})")
    return 0


@_guard
def _history(args: argparse.Namespace) -> int:
    from .store import open_store

    try:
        lid = int(str(args.id))
    except ValueError:
        raise ValueError(f"landmark id must be an integer, got {args.id!r}") from None
    with open_store(args.db) as st:
        lms = st.landmarks([lid])
        if not lms:
            raise ValueError(f"{args.db}: no landmark {args.id}")
        lm = lms[0]
        con = st.con
        ev = con.execute("SELECT e.drive_id, d.bag, e.same, e.changed, e.missed, e.appeared, e.first_stamp_ns,"
                         " e.last_stamp_ns, e.scored, e.logodds FROM evidence e JOIN drives d ON d.id = e.drive_id"
                         " WHERE landmark_id = ? ORDER BY e.drive_id", (lid,)).fetchall()
        events = con.execute("SELECT e.drive_id, d.kind, e.old_status, e.new_status, e.confidence, e.first_stamp_ns,"
                             " e.last_stamp_ns, e.created_utc, e.reason FROM events e JOIN drives d ON"
                             " d.id = e.drive_id WHERE landmark_id = ? ORDER BY e.id", (lid,)).fetchall()
        decision = st.decision(lid)
        nobs = con.execute("SELECT source, COUNT(*) FROM observations WHERE landmark_id = ? GROUP BY source",
                           (lid,)).fetchall()
    pos = "tentative (no position)" if lm.X is None else "at ({:.2f}, {:.2f}, {:.2f}) +- {:.2f} m".format(
        *lm.position, lm.sigma_m)
    print(f"landmark {lid}: {lm.category} {pos}, {lm.origin}-born, status {lm.status} "
          f"(confidence {lm.confidence:.2f}); observations " + ", ".join(f"{s} {n}" for s, n in nobs))
    votes = dict(decision["votes"]) if decision else {}
    svotes = dict(decision["score_votes"]) if decision else {}
    for did, bag, s, c, m, a, t0, t1, ns, lo in ev:
        v, sv = votes.get(int(did)), svotes.get(int(did))
        say = "" if v is None else f"; votes {v}" if v else "; too few views to vote"
        scores = f"; scored {ns}" + (f", mean change log-odds {lo / ns:.2f}" if ns else "")
        scores += "" if sv is None else f", scores vote {sv}" if sv else ""
        print(f"  drive {did} {bag}: same {s}, changed {c}, missed {m}, appeared {a} (stamps {t0}..{t1}){say}"
              f"{scores}")
    if decision:
        print(f"  decision: {decision['reason']}")
    for did, kind, old, new, conf, t0, t1, when, why in events:
        print(f"  event: {old or 'created'} -> {new} (confidence {conf:.2f}) by {kind} {did} at {when}"
              + (f", stamps {t0}..{t1}" if t0 is not None else "") + (f" ({why})" if why else ""))
    return 0


@_guard
def _export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .export import export

    if args.out:
        if not Path(args.out).resolve().parent.is_dir():
            raise ValueError(f"-o {args.out}: folder {Path(args.out).resolve().parent} does not exist")
        tmp = Path(str(args.out) + ".part")
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                n = export(args.db, args.format, fh)
            tmp.replace(args.out)
        finally:
            tmp.unlink(missing_ok=True)
        print(f"{n} landmarks to {args.out}", file=sys.stderr)
    else:
        try:
            export(args.db, args.format, sys.stdout)
            sys.stdout.flush()
        except BrokenPipeError:  # `| head`: the reader has what it wanted
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
