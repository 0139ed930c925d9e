"""The change node's object map (parameter ``map_db``): store, session, writer, outputs, counts.

``NodeMap(values, pipeline, node_name, log)`` at configure opens the store (a path or a
``postgresql://`` URL, ``mapping.store.open_store``), reads the landmarks near the keyframes
the pipeline holds (``mapping.live.load_near``) and closes it again (a missing, corrupt or
foreign store is a ValueError with one line: the configure fails). A posed keyframe that
comes later (the ``keyframes`` topic) has the landmarks near it read at the next frame, on the
worker thread (``_load_new_keyframes``: counted; a failed read or one over
``map_max_landmarks`` is logged and that keyframe's landmarks are not held, the frame goes on; the
next activation reads them again). The read holds the frame (a PostgreSQL store that does not
answer: up to its connect timeout, once per new keyframe). ``start()`` at activate
begins a live drive (``mapping.live.LiveSession``; with ``map_db_write`` a ``MapWriter``
thread with its own connection); ``frame_msgs`` runs one processed frame through the session
on the node's worker thread and gives ``map_changes`` and ``map_markers``; every
``map_db_batch_frames`` frames a batch goes to the writer, never waiting for it (a full queue
keeps the evidence for the next batch, counted; beyond ten batches' worth it is dropped,
counted and logged). ``stop()`` at deactivate / shutdown ends the drive: the last batch with
the candidate new objects, written before it returns (up to ``FLUSH_TIMEOUT_S``).
"""
from __future__ import annotations

import threading
from collections import Counter
from typing import Any, Callable, Dict, List, Optional, Set, Tuple

import numpy as np

from ..mapping.config import MapConfig
from ..mapping.live import LiveSession, MapWriter, Tentative, load_near, load_tentative, new_drive_id
from ..mapping.map_params import load_map_params
from . import map_msgs

FLUSH_TIMEOUT_S = 60.0
DROP_AFTER_BATCHES = 10  # a writer this far behind: the pending evidence is dropped (counted, logged)


def process_with_view(pipe: Any, frame: Any) -> Tuple[Any, Any]:
    """(PipelineResult or Skip, the live frame's EncodedView or None): what the map session needs."""
    out = pipe.process(frame)
    return out, (out.live_view if out.ok else None)


class NodeMap:
    """The object map of one configured change node."""

    def __init__(self, values: Dict[str, Any], pipeline: Any, node_name: str,
                 log: Callable[[str, str], None]) -> None:
        self.values, self.pipeline, self.node_name, self.log = values, pipeline, node_name, log
        self.cfg = load_map_params(values["map_params"]) if values.get("map_params") else MapConfig()
        self.spec = str(values["map_db"])
        self.lock = threading.Lock()  # the session: worker thread (frames) vs lifecycle (start / stop)
        self.session: Optional[LiveSession] = None
        self.writer: Optional[MapWriter] = None
        self.drive_id = ""
        self.counts: Counter = Counter()
        self.last: Tuple[int, int, int] = (0, 0, 0)  # held, visible, associated of the last frame
        self.wrote = False
        self.tentative: Tentative = ([], {}, {})  # set by _load
        self.covered: Set[Tuple[str, bytes]] = set()  # (keyframe id, pose) of the held keyframes read (_key)
        self.stale = False  # a later keyframe's read failed: the next activation reads them all again
        self.landmarks = self._load()

    @staticmethod
    def _key(kf: Any) -> Tuple[str, bytes]:
        """A keyframe as read: its id and pose (a keyframe sent again with a corrected pose is read again)."""
        return kf.keyframe_id, np.asarray(kf.frame.pose, np.float64).tobytes()

    def _posed(self) -> List[Any]:
        return [kf for kf in self.pipeline.store.keyframes() if kf.frame.K is not None and kf.frame.pose is not None]

    def _open(self) -> Any:
        from ..mapping.store import open_store

        try:
            store = open_store(self.spec)
        except (OSError, ValueError) as exc:
            raise ValueError(f"map_db: {exc}") from None
        store.warn = lambda text: self.log("warn", f"map_db: {text}")  # survey observations capped
        return store

    def _read(self, store: Any, views: List[Tuple[Any, Any]], held: Set[int] = frozenset(),
              held_tentative: Set[int] = frozenset()) -> Tuple[List[Any], Tentative]:
        """The landmarks and tentative landmarks near ``views`` that are not held yet (each kind capped at
        map_max_landmarks with the held ones)."""
        from ..mapping.store import display

        reach = self.cfg.far_m + float(self.values["keyframe_max_distance_m"])
        cap = int(self.values["map_max_landmarks"])
        try:
            lms = load_near(store, views, reach, cap, held)
            return lms, load_tentative(store, cap, views, reach, self.cfg.far_m, held_tentative)
        except store.errors + (ValueError,) as exc:
            raise ValueError(f"map_db {display(self.spec)}: {exc}") from None

    def _load(self) -> List[Any]:
        from ..mapping.store import display

        kfs = self._posed()
        views = [(kf.frame.K, kf.frame.pose) for kf in kfs]
        store = self._open()
        try:
            lms, self.tentative = self._read(store, views)
        finally:
            store.close()
        self.covered = {self._key(kf) for kf in kfs}
        self.where = (f"map_db {display(self.spec)}: {len(lms)} landmarks near the {len(views)} held keyframes "
                      f"with a pose, {len(self.tentative[0])} tentative ones (decided along their keyframe rays)")
        if not views:
            self.log("warn", f"map_db {display(self.spec)}: no held keyframe has a pose and camera_info: no landmark "
                             f"is loaded until one arrives on the keyframes topic (map_changes stay empty)")
        return lms

    def describe(self) -> str:
        return self.where + (", evidence written to the store" if self.values["map_db_write"] else "")

    def start(self) -> None:
        """A new live drive (an activation): landmarks re-read when the last drive was written or a later
        keyframe's read failed; a re-read that fails (the store gone, more than map_max_landmarks) is
        logged and counted, and the activation holds the landmarks it held (their totals as read then)."""
        with self.lock:
            if self.wrote or self.stale:
                try:
                    self.landmarks = self._load()
                except ValueError as exc:
                    self.counts["reloads_failed"] += 1
                    self.log("error", f"{exc}: this activation holds the {len(self.landmarks)} landmarks of the last "
                                      f"one (their evidence totals as read then)")
                self.wrote = self.stale = False
            self.drive_id = new_drive_id(self.node_name)
            self.session = LiveSession(self.landmarks, self.cfg, self.drive_id, self.tentative)
            if self.values["map_db_write"]:
                self.writer = MapWriter(self.spec, self.drive_id, self.cfg, int(self.values["map_db_queue_batches"]),
                                        self.log)

    def stop(self) -> None:
        """End the live drive: the last batch (with the candidate new objects) written, the writer closed."""
        with self.lock:
            sess, writer, self.session, self.writer = self.session, self.writer, None, None
        if writer is None:
            return
        if sess is not None:
            try:
                writer.q.put(sess.take_batch(final=True), timeout=FLUSH_TIMEOUT_S)
            except Exception:  # queue.Full: the writer is stuck
                self.counts["batches_dropped"] += 1
                self.log("error", f"map_db: the last batch of {self.drive_id} was not written (writer stuck)")
        if not writer.close(FLUSH_TIMEOUT_S):
            self.log("error", f"map_db: the writer did not finish within {FLUSH_TIMEOUT_S:.0f} s")
        self._count_writer(writer)
        self.wrote = True

    def _count_writer(self, w: MapWriter) -> None:
        self.counts["batches_written"] += w.written
        self.counts["batches_failed"] += w.failed
        self.counts["frames_written"] += w.frames_written

    def frame_msgs(self, frame: Any, result: Any, view: Any, header: Any, pose_frame: str, markers: bool
                   ) -> Dict[str, Any]:
        """``map_changes`` (and ``map_markers`` when ``markers``) of one processed frame; {} when the frame
        has no pose or camera_info (counted), no drive is active, or the map step failed (counted, logged:
        the frame's other outputs are published all the same)."""
        try:
            return self._frame_msgs(frame, result, view, header, pose_frame, markers)
        except Exception as exc:
            self.counts["errors"] += 1
            self.log("error", f"map step of frame {frame.stamp_ns} failed: {type(exc).__name__}: {exc}")
            return {}

    def _frame_msgs(self, frame: Any, result: Any, view: Any, header: Any, pose_frame: str, markers: bool
                    ) -> Dict[str, Any]:
        from ..mapping.update import live_frame

        if frame.pose is None or frame.K is None or view is None:
            self.counts["frames_without_pose"] += 1
            return {}
        with self.lock:
            sess = self.session
            if sess is None:
                return {}
            self._load_new_keyframes(sess)
            fm = sess.step(live_frame(frame, result, view, self.pipeline))
            self.counts["frames"] += 1
            self.last = (fm.held, fm.stats.visible, fm.stats.associated)
            self._maybe_batch(sess)
            mframe = self.values["map_frame"] or pose_frame or "map"
            out = {"map_changes": map_msgs.map_changes_msg(fm, header, mframe, self.drive_id)}
            if markers:
                mh = map_msgs.RCLPY("std_msgs/msg/Header", stamp=header.stamp, frame_id=mframe)
                out["map_markers"] = map_msgs.markers_msg(
                    ((lm, *sess.status(lm.id)[:2]) for lm in sess.held.landmarks), mh)
        return out

    def _load_new_keyframes(self, sess: LiveSession) -> None:
        """The landmarks near posed keyframes the pipeline got since the last read, into the session (and
        kept for the next activation). A failed read (store gone, more than map_max_landmarks) is logged
        and counted; those keyframes are read again at the next activation, not at every frame. Keyframes
        the pipeline no longer holds are forgotten (``covered`` is bounded by the held keyframes)."""
        posed = self._posed()
        now = {self._key(kf) for kf in posed}
        self.covered &= now
        kfs = [kf for kf in posed if self._key(kf) not in self.covered]
        if not kfs:
            return
        self.covered.update(self._key(kf) for kf in kfs)
        try:
            store = self._open()
            try:
                lms, tent = self._read(store, [(kf.frame.K, kf.frame.pose) for kf in kfs],
                                       {lm.id for lm in sess.held.landmarks}, {lm.id for lm in sess.held.tentative()[0]})
            finally:
                store.close()
        except Exception as exc:
            self.counts["keyframes_not_mapped"] += len(kfs)
            self.stale = True
            self.log("error", f"map: the landmarks near {len(kfs)} new keyframe(s) were not read (again at the next "
                              f"activation): {exc}")
            return
        added = sess.add(lms, tent)
        self.landmarks = list(sess.held.landmarks)
        self.tentative = sess.held.tentative()
        self.counts["keyframes_mapped"] += len(kfs)
        self.counts["landmarks_added"] += added
        self.log("info", f"map: {added} landmarks ({len(tent[0])} tentative) near {len(kfs)} new keyframe(s) held, "
                         f"{len(sess.held)} positioned in all")

    def _maybe_batch(self, sess: LiveSession) -> None:
        w, n = self.writer, int(self.values["map_db_batch_frames"])
        if w is None or len(sess.pending) < n:
            return
        if w.room() and w.put(sess.take_batch()):
            return
        self.counts["batches_deferred"] += 1
        if len(sess.pending) >= DROP_AFTER_BATCHES * n:
            b = sess.take_batch()
            sess.observer.forget(b.observations)  # the drive's end must not withdraw views the store never got
            self.counts["batches_dropped"] += 1
            self.counts["frames_dropped"] += b.frames
            self.log("error", f"map_db: the writer is {DROP_AFTER_BATCHES} batches behind; the evidence of "
                              f"{b.frames} frames ({b.frame_stamps[0]}..{b.frame_stamps[-1]}) is dropped")
        elif self.counts["batches_deferred"] % 10 == 1:  # throttled: counted every time
            self.log("warn", f"map_db: the writer's queue is full; {len(sess.pending)} frames wait for the next batch "
                             f"(deferred {self.counts['batches_deferred']} times)")

    def diagnostics(self) -> Dict[str, str]:
        w = self.writer
        c = Counter(self.counts)
        if w is not None:
            c.update({"batches_written": w.written, "batches_failed": w.failed, "frames_written": w.frames_written})
        held, vis, assoc = self.last
        kv = {"map_landmarks_held": str(held or len(self.landmarks)), "map_landmarks_visible": str(vis),
              "map_landmarks_associated": str(assoc), "map_frames": str(c["frames"]),
              "map_frames_without_pose": str(c["frames_without_pose"]), "map_errors": str(c["errors"]),
              "map_keyframes_mapped_later": str(c["keyframes_mapped"]),
              "map_keyframes_not_mapped": str(c["keyframes_not_mapped"]),
              "map_landmarks_added_later": str(c["landmarks_added"]), "map_reloads_failed": str(c["reloads_failed"]),
              "map_drive_id": self.drive_id}
        if self.values["map_db_write"]:
            for k in ("batches_written", "batches_failed", "batches_deferred", "batches_dropped", "frames_written",
                      "frames_dropped"):
                kv[f"map_db_{k}"] = str(c[k])
            if w is not None and w.last_error:
                kv["map_db_last_error"] = w.last_error
        return kv
