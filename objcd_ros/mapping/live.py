"""The object map in a live node: one map session per activation (no rclpy).

``objcd map update`` reads a whole drive and then writes it; a live node has no end of
the drive to wait for. ``LiveSession`` runs the same per-frame pieces as the update
(``update.live_frame`` gives the map's view of a pipeline result, ``Observer.step``
the visibility, association and evidence) over landmarks held in memory: those near the
keyframes the node holds (``load_near``), more when a keyframe comes later
(``LiveSession.add``), and after every frame says, per landmark
with evidence from that frame, its status decided (``evidence.vote``) from the
store's evidence per drive plus this session's as one more drive.

The drive of a live node is one activation: ``LiveSession.drive_id``
("live:<node>:<start UTC>:<random>") is its fingerprint in the store. With writing on,
``take_batch`` hands the evidence of the last frames to a ``MapWriter`` (its own thread
and store connection), which appends it in one transaction per batch to that drive
(``update.apply_evidence``: the evidence rows of the drive are summed into, statuses
re-decided from the evidence per drive, ``evidence.vote``, an event per status change). The drive row's
``stats`` holds the last batch written (``batches``), so a batch is never applied twice.
The final batch (``final=True``, at deactivate / shutdown) also carries the candidate
new objects (``update._candidates``, as at the end of an updated drive). A killed node
loses the batches not yet committed; a committed batch is whole (one transaction).
"""
from __future__ import annotations

import datetime as _dt
import json
import queue
import threading
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Collection, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .config import MapConfig
from .evidence import Counts, Landmark, Observation, vote
from .observe import FrameStats, LiveFrame, Observer
from .store import index_boxes
from .update import tentative_ids, tentative_survey

LIVE_BAG_PREFIX = "live:"


# ------------------------------------------------------------------ landmarks held in memory
def near_boxes(views: Sequence[Tuple[np.ndarray, np.ndarray]], reach_m: float) -> List[Tuple[np.ndarray, np.ndarray]]:
    """Per keyframe pose (K unused here, T_map_cam), the cube of half side ``reach_m`` around its camera:
    every live frame the pipeline compares with that keyframe (within keyframe_max_distance_m of it)
    sees at most far_m, so reach_m = far_m + keyframe_max_distance_m holds every landmark it could see."""
    return [(T[:3, 3] - reach_m, T[:3, 3] + reach_m) for _K, T in views]


def load_near(store: Any, views: Sequence[Tuple[np.ndarray, np.ndarray]], reach_m: float, max_landmarks: int,
              held: Collection[int] = ()) -> List[Landmark]:
    """The positioned landmarks of ``store`` near the keyframe poses (``near_boxes``), with their survey
    observations, by id, but those in ``held`` (already in memory); ValueError when they and ``held``
    are more than ``max_landmarks`` (counted before they are read)."""
    ids = set()
    for lo, hi in near_boxes(views, reach_m):
        ids.update(store.ids_in_box(lo, hi))
    ids.difference_update(held)
    if len(ids) + len(held) > max_landmarks:
        more = f" (and {len(held)} held)" if held else ""
        raise ValueError(f"{len(ids)} landmarks near the keyframes{more}, more than map_max_landmarks {max_landmarks}")
    return store.landmarks(sorted(ids), with_survey_obs=True)


Tentative = Tuple[List[Landmark], Dict[int, tuple], Dict[str, float]]


def load_tentative(store: Any, max_landmarks: int, views: Optional[Sequence[Tuple[np.ndarray, np.ndarray]]] = None,
                   reach_m: float = 0.0, far_m: float = float("inf"), held: Collection[int] = ()) -> Tentative:
    """The store's tentative survey landmarks with what their rays need (``update.tentative_survey``):
    with ``views``, those whose ray box (``tentative_rtree``) meets a keyframe's cube (``near_boxes``,
    as ``load_near``), else (or when the store's ray boxes span less than ``far_m``) all of them; never
    those in ``held``; ValueError when they and ``held`` are more than ``max_landmarks`` (counted before
    they are read)."""
    if views is not None and store.tentative_depth() >= far_m:
        ids = sorted({i for lo, hi in near_boxes(views, reach_m) for i in store.tentative_ids_in_box(lo, hi)})
    else:
        ids = tentative_ids(store)
    ids = [i for i in ids if i not in held]
    if len(ids) + len(held) > max_landmarks:
        more = f" (and {len(held)} held)" if held else ""
        raise ValueError(f"{len(ids)} tentative landmarks{more}, more than map_max_landmarks {max_landmarks}")
    return tentative_survey(store, ids)


class HeldLandmarks:
    """The query ``Observer`` needs (landmarks whose index box meets [lo, hi], by id) over landmarks in
    memory: the same boxes as the store's R*Tree (``store.index_boxes``: both points +- half the larger side).
    ``add`` takes more (landmarks near a keyframe the node got later); ``tentative_near`` gives each
    tentative survey landmark to the observer once, so rays added later are checked from then on."""

    def __init__(self, landmarks: Sequence[Landmark], tentative: Optional[Tentative] = None) -> None:
        self.landmarks: List[Landmark] = []
        self._tentative: Tentative = ([], {}, {})
        self._given = 0  # tentative landmarks handed to the observer (tentative_near)
        self.add(landmarks, tentative)

    def add(self, landmarks: Sequence[Landmark], tentative: Optional[Tentative] = None) -> List[Landmark]:
        """Hold more landmarks (positioned ones and tentative ones, each id once); the ones added."""
        have = self.ids()
        new = [lm for lm in landmarks if lm.X is not None and lm.id not in have]
        self.landmarks = sorted(self.landmarks + new, key=lambda lm: lm.id)
        self.lo, self.hi = index_boxes(self.landmarks)
        if tentative is not None:
            lms, keyframes, prior = tentative
            tent = [lm for lm in lms if lm.id not in have]
            have.update(lm.id for lm in tent)
            old, old_kf, old_prior = self._tentative
            self._tentative = (old + tent, {**old_kf, **keyframes}, old_prior or prior)
            new += tent
        return new

    def ids(self) -> set:
        """Ids of every held landmark, tentative ones included."""
        return {lm.id for lm in self.landmarks} | {lm.id for lm in self._tentative[0]}

    def __len__(self) -> int:
        return len(self.landmarks)

    def __call__(self, lo: np.ndarray, hi: np.ndarray) -> List[Landmark]:
        hit = np.all((self.hi >= lo) & (self.lo <= hi), axis=1)
        return [self.landmarks[i] for i in np.flatnonzero(hit)]

    def tentative(self) -> Tentative:
        """The tentative survey landmarks, keyframes and size prior the observer's rays need."""
        return self._tentative

    def tentative_near(self, lo: np.ndarray, hi: np.ndarray, far_m: float) -> Tentative:
        """``Observer._ray_set``'s query: the held tentative landmarks not given before (all of them at
        the first frame: they were chosen near the keyframes), with the keyframes and size prior."""
        lms, keyframes, prior = self._tentative
        new, self._given = lms[self._given:], len(lms)
        return new, keyframes, prior


# ------------------------------------------------------------------ one frame's answer
FRAME_KINDS = ("same", "changed", "missed")


@dataclass
class LandmarkState:
    """One landmark after a frame that gave it evidence."""

    landmark: Landmark
    status: str
    confidence: float
    totals: Counts  # the store's totals at load + this session's
    frame_kind: str  # same | changed | missed
    live_index: int = -1  # the associated live detection (-1 for missed)
    change_score: Optional[float] = None  # the associated pair's change score, when computed


@dataclass
class FrameMap:
    """What the map session says after one live frame."""

    stamp_ns: int
    stats: FrameStats
    held: int
    landmarks: List[LandmarkState] = field(default_factory=list)


@dataclass
class Batch:
    """Evidence of consecutive frames of a live drive (the dicts ``update.apply_evidence`` reads)."""

    seq: int
    frame_stamps: List[int]
    evidence: Dict[int, Counts] = field(default_factory=dict)
    observations: Dict[int, List[Observation]] = field(default_factory=dict)
    stamps: Dict[int, Tuple[int, int]] = field(default_factory=dict)  # per landmark: first, last stamp
    observer: Optional[Observer] = None  # the final batch: its tracker gives the candidate new objects
    withdrawn: List[Tuple[int, Observation]] = field(default_factory=list)  # earlier batches' observations to drop
    final: bool = False

    @property
    def frames(self) -> int:
        return len(self.frame_stamps)


def _delta(after: Counts, before: Optional[Counts]) -> Counts:
    return after.minus(before or Counts())


def _live_index(live: LiveFrame, box: Tuple[float, ...]) -> int:
    hit = np.flatnonzero(np.all(np.asarray(live.boxes, np.float64) == np.asarray(box, np.float64), axis=1))
    return int(hit[0]) if len(hit) else -1


def new_drive_id(node: str) -> str:
    """The fingerprint of one activation of a live node in the store."""
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{LIVE_BAG_PREFIX}{node}:{now}:{uuid.uuid4().hex[:12]}"


class LiveSession:
    """The map session of one activation (one live drive). Not thread-safe: one caller at a time."""

    def __init__(self, landmarks: Sequence[Landmark], cfg: MapConfig, drive_id: str,
                 tentative: Optional[Tentative] = None) -> None:
        self.cfg = cfg
        self.drive_id = drive_id
        self.held = HeldLandmarks([], None)
        self.by_id: Dict[int, Landmark] = {}
        self.base: Dict[int, list] = {}  # the store's evidence per drive, per landmark
        self.add(landmarks, tentative)
        self.session: Dict[int, Counts] = {}  # this activation's evidence, all frames
        self.observer = Observer(cfg, self.held, cfg.live_max_gap)
        self.pending: List[int] = []  # stamps of the frames since the last batch
        self.seq = 0
        self.frames = 0

    def add(self, landmarks: Sequence[Landmark], tentative: Optional[Tentative] = None) -> int:
        """Hold more landmarks from now on (those near a keyframe that came later); how many were new."""
        new = self.held.add(landmarks, tentative)
        for lm in new:
            self.by_id[lm.id] = lm
            self.base[lm.id] = list(lm.drive_counts)
        return len(new)

    def status(self, lid: int) -> Tuple[str, float, Counts]:
        """(status, confidence, totals) of a held landmark now."""
        v = vote(self.by_id[lid], self.base.get(lid, []) + [(0, self.session.get(lid, Counts()))],
                 self.cfg)  # drive 0: this activation
        return v.status, v.confidence, v.total

    def step(self, live: LiveFrame) -> FrameMap:
        """One processed live frame (with pose and K) into the session; the landmarks it gave evidence for."""
        obs = self.observer
        before = {lid: Counts().add(c) for lid, c in obs.evidence.items()}  # copies
        n_obs = {lid: len(v) for lid, v in obs.observations.items()}
        st = obs.step(live)
        self.frames += 1
        self.pending.append(int(live.view.stamp_ns))
        out = FrameMap(int(live.view.stamp_ns), st, len(self.held))
        for lid in sorted(obs.evidence):
            d = _delta(obs.evidence[lid], before.get(lid))
            if not d:
                continue
            self.session[lid] = self.session.get(lid, Counts()).add(d)
            kind = next(k for k in FRAME_KINDS if getattr(d, k) > 0)  # > 0: moved views (Observer._check_place)
            new = obs.observations.get(lid, [])[n_obs.get(lid, 0):]
            j, score = (-1, None) if not new else (_live_index(live, new[-1].box), new[-1].change_distance)
            status, conf, total = self.status(lid)
            out.landmarks.append(LandmarkState(self.by_id[lid], status, conf, total, kind, j, score))
        return out

    def take_batch(self, final: bool = False) -> Batch:
        """The evidence since the last batch (the observer starts a new one); ``final`` ends the drive."""
        obs = self.observer
        self.seq += 1
        b = Batch(self.seq, self.pending, obs.evidence, obs.observations, obs.stamps,
                  observer=obs if final else None, final=final, withdrawn=obs.withdrawn)
        obs.evidence, obs.observations, obs.stamps, obs.withdrawn = {}, {}, {}, []
        self.pending = []
        return b


# ------------------------------------------------------------------ the writer
def late_withdrawals(batch: Batch) -> None:
    """Into the final batch: what ``update._candidates`` changed in its observer's evidence after the batch was
    taken (``update.settle_rays`` gives back a ray's "same" views: count deltas, and observations to drop, from
    this batch when it holds them, else from the store)."""
    obs = batch.observer
    for lid, c in obs.evidence.items():
        batch.evidence[lid] = batch.evidence.get(lid, Counts()).add(c)
    for lid, o in obs.withdrawn:
        held = batch.observations.get(lid, [])
        if any(x is o for x in held):
            batch.observations[lid] = [x for x in held if x is not o]
        else:
            batch.withdrawn.append((lid, o))
    obs.evidence, obs.withdrawn = {}, []


def write_batch(store: Any, drive_id: str, batch: Batch, cfg: MapConfig, stats: Dict[str, Any]) -> str:
    """One batch of a live drive in one transaction (the drive row made by the first); what happened.
    A batch whose number the drive row already holds is not applied again."""
    from .update import DriveSummary, _candidates, apply_evidence, fold_new_landmarks  # noqa: F811

    summ = DriveSummary(bag=drive_id)
    new = _candidates(batch.observer, store, cfg, summ) if batch.final and batch.observer is not None else []
    if batch.final and batch.observer is not None:
        late_withdrawals(batch)
    with store.transaction() as con:
        row = con.execute("SELECT id, stats, first_stamp_ns, last_stamp_ns, frames FROM drives"
                          " WHERE fingerprint = ?", (drive_id,)).fetchone()
        if row is not None and int(json.loads(row[1]).get("batches", 0)) >= batch.seq:
            return f"batch {batch.seq} already in the store"
        if not batch.evidence and not new and row is None:
            return f"batch {batch.seq}: nothing observed"  # no drive row until the drive observed something
        st = {**stats, "live": True, "batches": batch.seq, "final": batch.final,
              "candidates": dict(summ.candidates)}
        stamps = list(batch.frame_stamps)
        if row is None:
            did = store.add_drive(con, "drive", drive_id, drive_id, stamps, batch.frames, batch.frames, st)
        else:
            did = int(row[0])
            lo = min([s for s in [row[2], *stamps] if s is not None], default=None)
            hi = max([s for s in [row[3], *stamps] if s is not None], default=None)
            frames = int(row[4]) + batch.frames
            con.execute("UPDATE drives SET first_stamp_ns = ?, last_stamp_ns = ?, frames = ?, used_frames = ?,"
                        " stats = ? WHERE id = ?", (lo, hi, frames, frames, json.dumps(st, sort_keys=True), did))
        fold_new_landmarks(store, con, did, batch, new, cfg)
        apply_evidence(store, con, did, batch, cfg, summ)
    return (f"batch {batch.seq}: {batch.frames} frames, {summ.landmarks_touched} landmarks, "
            f"{len([n for n in new if not n.id])} new objects, status changes {dict(summ.events) or 'none'}")


class MapWriter:
    """Appends batches of a live drive to a store from its own thread (its own connection). ``put`` never
    blocks: the queue is bounded (``room()`` says whether a batch fits); ``flush`` waits for it to drain."""

    def __init__(self, spec: str, drive_id: str, cfg: MapConfig, max_batches: int = 4,
                 log: Callable[[str, str], None] = lambda level, text: None,
                 opener: Optional[Callable[[str], Any]] = None) -> None:
        from .store import open_store

        self.spec, self.drive_id, self.cfg, self.log = spec, drive_id, cfg, log
        self.q: "queue.Queue[Optional[Batch]]" = queue.Queue(maxsize=max(1, int(max_batches)))
        self.written = self.failed = 0
        self.frames_written = 0
        self.last_error = ""
        self._opener = opener or open_store
        self._thread = threading.Thread(target=self._run, name="objcd-map-writer", daemon=True)
        self._thread.start()

    def room(self) -> bool:
        return not self.q.full()

    def put(self, batch: Batch) -> bool:
        """Queue a batch; False (nothing queued) when the queue is full."""
        try:
            self.q.put_nowait(batch)
            return True
        except queue.Full:
            return False

    def _run(self) -> None:
        store = None
        try:
            store = self._opener(self.spec)
        except Exception as exc:  # the store went away since configure: every batch is counted as failed
            self.last_error = f"cannot open the map store: {exc}"
            self.log("error", self.last_error)
        while True:
            b = self.q.get()
            try:
                if b is None:
                    return
                if store is None:
                    self.failed += 1
                    continue
                text = write_batch(store, self.drive_id, b, self.cfg, {"node": self.drive_id})
                self.written += 1
                self.frames_written += b.frames
                self.log("info" if b.final else "debug", f"map store: {text}")
            except Exception as exc:  # one failed batch (rolled back) does not stop the writer
                self.failed += 1
                self.last_error = f"batch {b.seq if b else '-'} not written: {exc}"
                self.log("error", f"map store: {self.last_error}")
            finally:
                self.q.task_done()
                if b is None and store is not None:
                    store.close()

    def flush(self, timeout_s: float = 60.0) -> bool:
        """Wait until every queued batch is written (or failed); False on timeout."""
        import time

        end = time.monotonic() + timeout_s
        while self.q.unfinished_tasks and time.monotonic() < end:
            time.sleep(0.02)
        return not self.q.unfinished_tasks

    def close(self, timeout_s: float = 60.0) -> bool:
        """Flush, then end the thread (closing its connection); False when it did not end in time."""
        self.flush(timeout_s)
        try:
            self.q.put(None, timeout=timeout_s)
        except queue.Full:
            return False
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
