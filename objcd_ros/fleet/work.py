"""A fleet worker's job and the writer's: drives read by the model in parallel, applied in order.

A worker (``DriveWorker``) loads the model and the survey keyframes once (their encodings
read from the store, made there by ``objcd map build``), then turns each drive into a
``DriveReading``: per processed frame a ``FrameRecord`` (what the map needs of the pipeline's
result, plus the live RoI features the change net compares) and the RoI features of the
keyframes it used. It never writes to the store: what the map does with a
frame depends on the store as left by the drives before it, so that part runs in the
writer, in list order (``apply_reading``), with the same functions ``objcd map update``
runs (``update.observe_frame`` / ``finish_drive``, ``seams.ChangeScorer``). That is why
a fleet run ends with the same store as ``objcd map update`` on the same drives in the
same order, and why a retried worker task cannot apply anything twice.
"""
from __future__ import annotations

import os
import resource
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from ..mapping import seams
from ..mapping.config import MapConfig
from ..mapping.observe import LiveFrame, Observer
from ..mapping.store import MapStore
from ..mapping.update import DriveSummary, LandmarkCache, finish_drive, live_frame, observe_frame, read_drive


@dataclass
class FrameRecord:
    """One processed live frame as the map's ``LiveFrame`` needs it, without the model."""

    live: LiveFrame  # change_distance None: rebuilt by ``to_live`` from the features below
    kf_key: Any  # the nearest keyframe's id (its features: DriveReading.kf_features)
    live_features: Optional[tuple]  # (RoI features, pixel patches or None, boxes) of the live objects; None: no keyframe

    def to_live(self, scorer: Any, kf_features: Dict[Any, tuple]) -> LiveFrame:
        lf = self.live
        if self.live_features is not None and self.kf_key in kf_features:
            kf, live = kf_features[self.kf_key], self.live_features
            lf.change_distance = lambda ki, li: scorer(kf, ki, live, li)
        return lf


@dataclass
class DriveReading:
    """What a worker returns for one drive."""

    bag: str
    fingerprint: str
    summary: DriveSummary  # frames read / processed / skipped (the map's counts follow at apply)
    stamps: List[int] = field(default_factory=list)
    records: List[FrameRecord] = field(default_factory=list)
    kf_features: Dict[Any, tuple] = field(default_factory=dict)  # keyframe id -> (RoI features, pixels, boxes)
    seconds: float = 0.0
    worker: str = ""
    worker_rss_mb: float = 0.0

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.seconds / max(1, self.summary.processed)


def _np(t: Any) -> np.ndarray:
    return t.detach().cpu().numpy()


def _features(view: Any) -> tuple:
    return tuple(None if x is None else _np(x) for x in seams.view_features(view))


def rss_mb() -> float:
    """Peak resident memory of this process (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class DriveWorker:
    """The model and the survey keyframes, loaded once; ``observe`` turns drives into readings."""

    def __init__(self, values: Dict[str, Any], survey_bag: str, detections_topic: str = "",
                 threads: int = 1, model: Any = None, log: Callable[[str], None] = lambda s: None,
                 store: str = "") -> None:
        import torch

        from ..mapping.build import load_survey_keyframes
        from ..mapping.encodings import SurveyEncodings, from_spec

        if threads > 0:
            torch.set_num_threads(threads)
        self.values, self.detections_topic = values, detections_topic
        self.pipe = seams.open_pipeline(values, model, log)
        # the survey keyframes' encodings made at build, read from the store (else the model runs on them)
        self.encodings = from_spec(store, self.pipe, log) if store else SurveyEncodings("")
        self.keyframes = load_survey_keyframes(self.pipe, survey_bag, values, self.encodings)

    def survey_note(self) -> str:
        """Why this worker detected the survey keyframes again ("" when it read their encodings)."""
        return self.encodings.said

    def change_net(self) -> Any:
        """The change scorer (the writer computes the change scores the map asks for with it)."""
        return seams.change_scorer(self.pipe.model)

    def observe(self, bag: str, fingerprint: str) -> DriveReading:
        """Every frame of one drive through the pipeline (no store access)."""
        t0 = time.perf_counter()
        rd = DriveReading(bag, fingerprint, DriveSummary(bag=bag), worker=f"pid {os.getpid()}")
        for ns, fr, res, lv in read_drive(self.pipe, bag, self.values, self.detections_topic, rd.summary):
            lf = live_frame(fr, res, lv, self.pipe)
            kf = self.pipe.store.get(res.keyframe.keyframe_id)
            key = res.keyframe.keyframe_id
            if lf.change_distance is not None and kf is not None:
                rd.kf_features.setdefault(key, _features(kf.encoded))
                live_features = _features(lv)
            else:
                live_features = None
            lf.change_distance = None
            rd.stamps.append(ns)
            rd.records.append(FrameRecord(lf, key, live_features))
        rd.seconds = time.perf_counter() - t0
        rd.worker_rss_mb = rss_mb()
        return rd

    def close(self) -> None:
        self.pipe.close()


def apply_reading(store: MapStore, rd: DriveReading, cfg: MapConfig, change_net: Any) -> DriveSummary:
    """The writer: the map's step over the reading's frames against the store as it is now, then the
    drive in one transaction (``objcd map update``'s functions; a drive already there is skipped)."""
    summ = rd.summary
    if store.drive_id(rd.fingerprint) is not None:
        summ.outcome = "already in the map (same fingerprint): nothing changed"
        return summ
    obs = Observer(cfg, LandmarkCache(store), cfg.live_max_gap)
    for rec in rd.records:
        observe_frame(obs, rec.to_live(change_net, rd.kf_features), summ)
    return finish_drive(store, rd.bag, rd.fingerprint, obs, cfg, summ, rd.stamps)


def describe_error(exc: BaseException) -> str:
    """One line for a drive a worker could not read (Ray wraps the worker's exception)."""
    cause = getattr(exc, "cause", None) or exc
    if isinstance(cause, BaseException) and cause is not exc:
        exc = cause
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, (OSError, ValueError)) else f"{type(exc).__name__}: {text}"


def log_stderr(s: str) -> None:
    print(s, file=sys.stderr)


__all__ = ["DriveReading", "DriveWorker", "FrameRecord", "apply_reading", "describe_error", "rss_mb"]
