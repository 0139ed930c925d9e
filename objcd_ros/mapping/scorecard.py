"""Map-level figures in one call: ``objcd map build`` + ``update`` + ``eval`` on a synth street.

For ``scripts/demo`` (and benchmarks): the same commands a user runs, in this process (the
model and torch are loaded once per command, not per process), their output in a log file.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

MAP_DETECTIONS = "/map/camera/detections"
DRIVE_DETECTIONS = "/camera/detections"


@dataclass
class Scorecard:
    text: str  # format_scores(...) of the map (and the report, when given)
    scores: dict[str, Any]  # evaluate_map(...) (with "report" when given)
    seconds: float  # build + update + eval
    db: Path
    log: Path
    survey_cached: bool = False  # the survey map came from the cache (no build)


def _stamp(paths: Sequence[Path], extra: Sequence[str]) -> str:
    """What a cached survey map depends on: the files' sizes and times, and the settings."""
    parts = list(extra)
    for p in paths:
        files = sorted(f for f in (p.rglob("*") if p.is_dir() else [p]) if f.is_file()) if p.exists() else []
        parts += [f"{f}:{f.stat().st_size}:{f.stat().st_mtime_ns}" for f in files]
    return "\n".join(parts)


def _survey_inputs(map_bag: Path) -> list[Path]:
    root = Path(__file__).resolve().parents[1]
    return [map_bag, root / "models", *sorted((root / "mapping").glob("*.py"))]


def score_street(map_bag: str | Path, drives: Sequence[str | Path], ground_truth: str | Path, db: str | Path,
                 external: bool, report: Optional[str | Path] = None, settings: Sequence[str] = (),
                 log: Optional[str | Path] = None, survey_cache: Optional[str | Path] = None) -> Scorecard:
    """Build ``db`` from ``map_bag``, update it with ``drives``, score it against ``ground_truth``.

    ``external``: the bags' ground-truth boxes as detections (detection_source external, the
    synth-bag topics), else the shipped model. ``settings``: more ``--set KEY=VALUE``.
    ``survey_cache``: keep the built survey map there and reuse it while the map bag, the model
    files, the mapping code and the settings are unchanged (the update still runs).
    ValueError naming the step when a command fails (its output is in ``log``)."""
    import shutil

    from ..cli import main
    from .evaluate import format_scores, load_ground_truth, score_map

    db, log = Path(db), Path(log) if log else Path(db).with_suffix(".log")
    sets = list(settings) + (["detection_source=external"] if external else [])
    common = (["--set", *sets] if sets else []) + ["--no-progress"]
    cache = Path(survey_cache) if survey_cache else None
    stamp = _stamp(_survey_inputs(Path(map_bag)), sets) if cache else ""
    cached = cache is not None and cache.is_file() and _read(cache.with_suffix(".stamp")) == stamp
    t0 = time.monotonic()
    steps = [] if cached else [("build", ["map", "build", str(map_bag), "-o", str(db), *common]
                                + (["--detections-topic", MAP_DETECTIONS] if external else []))]
    steps.append(("update", ["map", "update", str(db), *map(str, drives), *common]
                  + (["--detections-topic", DRIVE_DETECTIONS] if external else [])))
    if cached:
        shutil.copyfile(cache, db)
    with open(log, "w") as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
        if cached:
            print(f"survey map from {cache} (built before from the same inputs)")
        for name, argv in steps:
            rc = main(argv)
            if rc != 0:
                raise ValueError(f"objcd map {name} failed (exit {rc}); see {log}")
            if name == "build" and cache is not None:
                shutil.copyfile(db, cache)  # closed store: no write-ahead log left beside it
                cache.with_suffix(".stamp").write_text(stamp)
    ev, rev = score_map(db, load_ground_truth(ground_truth), report)
    return Scorecard(format_scores(ev, rev), ev, time.monotonic() - t0, db, log, cached)


def _read(p: Path) -> Optional[str]:
    try:
        return p.read_text()
    except OSError:
        return None
