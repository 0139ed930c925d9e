"""``objcd fleet DRIVE_BAG... --map MAP [--workers N] [--address RAY_ADDRESS]``.

Drives (bag folders, or text files listing bags one per line) are fingerprinted first:
drives already in the store, or listed twice, are skipped and said so; a bag that is
missing or not a rosbag2 bag is reported with its path and reason. The rest are read by N
workers (Ray actors when Ray is installed and N > 1, else one in-process worker: the same
code) and applied by this process in list order, one transaction per drive. Exit 0 when
every drive landed or was skipped, 1 when any failed (the others land all the same).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

from ..cli_options import add_run_options
from ..mapping.update import DriveSummary

BAG_SUFFIXES = (".mcap", ".db3")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "fleet", help="fold many drives into a map store in parallel (Ray), one writer, in list order",
        description="Read drives in parallel (Ray actors, the model loaded once per worker) and apply them to "
                    "the map store in the order given, one transaction per drive: the same store as objcd map "
                    "update on the same drives in that order (docs/fleet.md).")
    p.add_argument("drives", nargs="+", metavar="DRIVE_BAG", help="drive bags, or text files listing bags")
    p.add_argument("--map", required=True, metavar="MAP", help="the map store: a SQLite file or a postgresql:// URL")
    p.add_argument("--workers", type=int, default=2, help="parallel workers (1: serial, in-process; default 2)")
    p.add_argument("--address", default=None, help="a Ray cluster (default: RAY_ADDRESS, else a local Ray)")
    add_run_options(p, "parameters, as objcd map update")
    p.add_argument("--detections-topic", default="", help="the drives' external detections (as objcd replay)")
    p.set_defaults(func=_fleet)


@dataclass
class Outcome:
    bag: str
    status: str  # written | skipped | failed | unchanged
    summary: Optional[DriveSummary] = None
    reason: str = ""
    ms_per_frame: float = 0.0
    worker: str = ""
    rss_mb: float = 0.0
    apply_s: float = 0.0  # the writer's time for this drive (map step + transaction)

    def line(self) -> str:
        s = self.summary
        if s is None or not s.processed:
            return f"drive {self.bag}: {self.status}: {self.reason}"
        sk = ", ".join(f"{k} {v}" for k, v in sorted(s.skipped.items())) or "none"
        return (f"drive {self.bag}: {self.status} ({s.outcome}); frames {s.processed}/{s.frames_read} processed, "
                f"skipped {sum(s.skipped.values())} ({sk}); {self.ms_per_frame:.0f} ms/frame on {self.worker}")


def expand(items: List[str]) -> List[str]:
    """Bag paths: folders and bag files as given, other files read as lists (one per line, # comments)."""
    out = []
    for it in items:
        p = Path(it)
        if p.is_file() and p.suffix not in BAG_SUFFIXES:
            for ln in p.read_text(encoding="utf-8", errors="replace").splitlines():
                ln = ln.split("#", 1)[0].strip()
                if ln:
                    out.append(str((p.parent / ln) if not Path(ln).is_absolute() else Path(ln)))
        else:
            out.append(it)
    return out


def plan(store: Any, bags: List[str]) -> Tuple[List[Tuple[str, str]], Dict[str, Outcome]]:
    """(drives to read: (bag, fingerprint), outcomes decided already: missing / foreign / known / twice)."""
    from ..mapping import seams

    todo, decided, seen = [], {}, {}
    for i, bag in enumerate(bags):
        key = f"{i}:{bag}"
        if not Path(bag).exists():
            decided[key] = Outcome(bag, "failed", reason="no such bag")
            continue
        try:
            fp = seams.bag_fingerprint(bag)
        except (OSError, ValueError) as exc:
            decided[key] = Outcome(bag, "failed", reason=" ".join(str(exc).split()))
            continue
        if fp in seen:
            decided[key] = Outcome(bag, "skipped", reason=f"the same drive as {seen[fp]} (same fingerprint)")
        elif store.drive_id(fp) is not None:
            decided[key] = Outcome(bag, "skipped", reason="already in the map (same fingerprint): nothing changed")
        else:
            todo.append((bag, fp))
        seen.setdefault(fp, bag)
    return todo, decided


def _serial_readings(db: str, values: Dict[str, Any], survey: str, topic: str, todo: List[Tuple[str, str]],
                     box: Dict[str, Any], log) -> Iterator[Tuple[int, Any]]:
    from .work import DriveWorker

    w = DriveWorker(values, survey, topic, threads=0, store=db)
    box["change_net"] = w.change_net()
    if w.survey_note():
        log(f"objcd fleet: {w.survey_note()}")
    try:
        for i, (bag, fp) in enumerate(todo):
            try:
                yield i, w.observe(bag, fp)
            except (OSError, ValueError) as exc:
                yield i, exc
    finally:
        w.close()


def _ray_readings(db: str, workers: int, address: Optional[str], values: Dict[str, Any], survey: str, topic: str,
                  todo: List[Tuple[str, str]], box: Dict[str, Any], log) -> Iterator[Tuple[int, Any]]:
    from . import ray_runner as R

    log(f"objcd fleet: {R.start(workers, address)}; {workers} workers")
    try:
        pool = R.actors(workers, values, survey, topic, db)
        box["change_net"] = R.change_net(pool[0])
        note = R.survey_note(pool[0])
        if note:
            log(f"objcd fleet: workers: {note}")
        yield from R.readings(pool, todo)
    finally:
        R.stop()


def run_fleet(db: str, bags: List[str], values: Dict[str, Any], cfg: Any, topic: str = "", workers: int = 2,
              address: Optional[str] = None, progress: bool = True, log=None) -> List[Outcome]:
    """Read the drives (N workers), apply them in list order (this process, one transaction each)."""
    from ..mapping.store import open_store
    from . import ray_runner
    from .work import apply_reading, describe_error

    log = log or (lambda s: print(s, file=sys.stderr))
    store = open_store(db)
    try:
        survey = store.survey()
        if survey is None:
            raise ValueError(f"{db}: the map store has no survey (build it with objcd map build)")
        if not Path(survey[1]).exists():
            raise FileNotFoundError(f"{db}: its survey bag {survey[1]} is gone")
        from ..mapping.update import survey_values

        values = survey_values(values, store)  # as objcd map update: every survey keyframe held
        todo, decided = plan(store, bags)
        for o in decided.values():
            log(o.line())
        box: Dict[str, Any] = {}
        out: Dict[int, Outcome] = {}
        if todo:
            if address and not ray_runner.available():
                raise ValueError(f"--address {address}: Ray is not installed (pip install ray)")
            parallel = workers > 1 and ray_runner.available()
            if workers > 1 and not parallel:
                log("objcd fleet: Ray is not installed; reading the drives serially in-process")
            it = (_ray_readings(db, workers, address, values, survey[1], topic, todo, box, log) if parallel
                  else _serial_readings(db, values, survey[1], topic, todo, box, log))
            out = _apply_all(store, it, todo, cfg, box, progress, apply_reading, describe_error, log)
        todo_at = {bag: i for i, (bag, _) in enumerate(todo)}
        result = []
        for i, bag in enumerate(bags):
            result.append(decided.get(f"{i}:{bag}") or out[todo_at[bag]])
        return result
    finally:
        store.close()


def _apply_all(store, it, todo, cfg, box, progress, apply_reading, describe_error, log) -> Dict[int, Outcome]:
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="drive", file=sys.stderr, desc="fleet", leave=False)
    out: Dict[int, Outcome] = {}
    frames = 0
    try:
        for i, rd in it:
            bag = todo[i][0]
            if isinstance(rd, BaseException):
                out[i] = Outcome(bag, "failed", reason=describe_error(rd))
            else:
                t0 = time.perf_counter()
                summ = apply_reading(store, rd, cfg, box["change_net"])
                apply_s = time.perf_counter() - t0
                status = "written" if summ.outcome.startswith("written") else (
                    "skipped" if summ.outcome.startswith("already") else
                    "failed" if not summ.processed else "unchanged")
                why = "; ".join(summ.problems[:2]) if status == "failed" and summ.problems else summ.outcome
                out[i] = Outcome(bag, status, summ, why, rd.ms_per_frame, rd.worker, rd.worker_rss_mb, apply_s)
                frames += summ.frames_read
            log(out[i].line())
            if bar is not None:
                bar.set_postfix(frames=frames)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return out


def table(outcomes: List[Outcome]) -> str:
    rows = [("drive", "status", "frames", "processed", "skipped", "ms/frame", "landmarks", "worker", "note")]
    for o in outcomes:
        s = o.summary
        rows.append((o.bag, o.status, str(s.frames_read if s else "-"), str(s.processed if s else "-"),
                     str(sum(s.skipped.values()) if s else "-"), f"{o.ms_per_frame:.0f}" if s else "-",
                     str(s.landmarks_touched if s else "-"), o.worker or "-",
                     o.reason if o.status in ("failed", "skipped") else ""))
    w = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w[k]) for k, c in enumerate(r)).rstrip() for r in rows)


def _fleet(args: argparse.Namespace) -> int:
    from ..mapping.commands import drive_settings

    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    values, cfg = drive_settings(args, args.map)
    t0 = time.perf_counter()
    out = run_fleet(args.map, expand(args.drives), values, cfg, args.detections_topic, args.workers, args.address,
                    progress=not args.no_progress)
    print(table(out))
    n = {k: sum(o.status == k for o in out) for k in ("written", "skipped", "unchanged", "failed")}
    print(f"objcd fleet: {len(out)} drives in {time.perf_counter() - t0:.1f} s: " +
          ", ".join(f"{k} {v}" for k, v in n.items()))
    if n["failed"]:
        bad = next(o for o in out if o.status == "failed")
        print(f"objcd fleet: error: {n['failed']} drive(s) failed ({bad.bag}: {bad.reason})", file=sys.stderr)
        return 1
    return 0
