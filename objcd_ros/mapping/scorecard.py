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


def score_street(map_bag: str | Path, drives: Sequence[str | Path], ground_truth: str | Path, db: str | Path,
                 external: bool, report: Optional[str | Path] = None, settings: Sequence[str] = (),
                 log: Optional[str | Path] = None) -> Scorecard:
    """Build ``db`` from ``map_bag``, update it with ``drives``, score it against ``ground_truth``.

    ``external``: the bags' ground-truth boxes as detections (detection_source external, the
    synth-bag topics), else the shipped model. ``settings``: more ``--set KEY=VALUE``.
    ValueError naming the step when a command fails (its output is in ``log``)."""
    from ..cli import main
    from .evaluate import format_scores, load_ground_truth, score_map

    db, log = Path(db), Path(log) if log else Path(db).with_suffix(".log")
    sets = list(settings) + (["detection_source=external"] if external else [])
    common = (["--set", *sets] if sets else []) + ["--no-progress"]
    t0 = time.monotonic()
    with open(log, "w") as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
        steps = [("build", ["map", "build", str(map_bag), "-o", str(db), *common]
                  + (["--detections-topic", MAP_DETECTIONS] if external else [])),
                 ("update", ["map", "update", str(db), *map(str, drives), *common]
                  + (["--detections-topic", DRIVE_DETECTIONS] if external else []))]
        for name, argv in steps:
            rc = main(argv)
            if rc != 0:
                failed = name
                break
        else:
            failed = ""
    if failed:
        raise ValueError(f"objcd map {failed} failed (exit {rc}); see {log}")
    ev, rev = score_map(db, load_ground_truth(ground_truth), report)
    return Scorecard(format_scores(ev, rev), ev, time.monotonic() - t0, db, log)
