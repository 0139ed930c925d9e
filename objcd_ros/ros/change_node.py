"""``change_node``: the ROS 2 lifecycle node over the rclpy-free ``ChangePipeline``.

Lifecycle: configure loads the model and the map bag and creates the publishers;
activate subscribes (live and keyframe topics), enables the publishers and latches
``label_info``; deactivate unsubscribes; cleanup frees the model and the keyframes.
With ``autostart`` (default) the node configures and activates itself, so
``ros2 run objcd_ros change_node`` alone is a working node; a lifecycle manager can
drive it instead through the standard ``~/change_state`` / ``~/get_state`` services.

Callbacks only pair messages (``StampSynchronizer``) and hand the bundle to a
latest-frame-wins queue; one worker thread converts, runs the pipeline and
publishes. Bad input is a counted, logged skip (``SkipReason``); the node keeps
running. An invalid lifecycle request is refused with a logged reason; SIGINT /
SIGTERM and the ``shutdown`` transition end the process with exit code 0.
Topics, parameters, lifecycle, remaps, security: docs/node.md.
"""
from __future__ import annotations

import signal
import sys
import threading
import time
from collections import Counter
from typing import Any, Dict, List, Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.signals import SignalHandlerOptions
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from vision_msgs.msg import Detection2DArray, LabelInfo

from objcd_msgs.msg import MapLandmarkArray, ObjectChangeArray
from visualization_msgs.msg import MarkerArray

from ..pipeline import messages
from ..pipeline import params as P
from ..pipeline.skip import InputError, SkipReason
from . import convert
from .map_node import NodeMap, process_with_view
from .stats import NodeStats
from .sync import Emission, LatestQueue, StampSynchronizer, Stream
from .topics import COMPRESSED_SUFFIX, KEYFRAME_TOPICS, LIVE_TOPICS, usage_text, wants_help

RCLError = _rclpy.RCLError

NODE_NAME = "change_node"
OUTPUT_TYPES = {"detections": Detection2DArray, "keyframe_detections": Detection2DArray,
                "changes": ObjectChangeArray, "change_mask": Image, "keyframe_change_mask": Image,
                "debug_image": Image, "debug_image/compressed": CompressedImage}
MAP_OUTPUT_TYPES = {"map_changes": MapLandmarkArray, "map_markers": MarkerArray}  # with map_db only
KEYFRAME_WAIT_NS = 2_000_000_000  # keyframe companions (latched) are waited for this long at least
COMPANION_GRACE_NS = 5_000_000_000  # the first live frames wait this long for a first camera_info / pose
SKIP_SUMMARY_S = 10.0  # every skip is in a per-reason log summary at most this often (the warnings are throttled)


class ParameterError(ValueError):
    """A parameter value refused at start (the message says which and why)."""


def _qos(reliability: str, depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=QoSHistoryPolicy.KEEP_LAST, depth=int(depth),
        reliability=QoSReliabilityPolicy.RELIABLE if reliability == "reliable" else QoSReliabilityPolicy.BEST_EFFORT,
        durability=QoSDurabilityPolicy.TRANSIENT_LOCAL if latched else QoSDurabilityPolicy.VOLATILE)


def _descriptor(name: str, p: P.Param) -> ParameterDescriptor:
    d = ParameterDescriptor(name=name, description=p.description, read_only=False)
    if p.range is not None and p.type is float:  # a model_own parameter also takes -1 (checked by P.validate)
        lo = min(float(p.range[0]), P.MODEL_OWN) if p.model_own else float(p.range[0])
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=float(p.range[1]), step=0.0)]
    elif p.range is not None and p.type is int:
        d.integer_range = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    if p.choices is not None:
        d.additional_constraints = "one of: " + ", ".join(repr(c) for c in p.choices)
    if not p.runtime:
        d.additional_constraints = (d.additional_constraints + "; " if d.additional_constraints else "") + \
            "read at configure: set it while unconfigured or inactive, applied at the next configure"
    return d


class ChangeNode(LifecycleNode):
    """OBJ-CDNet change detection between live frames and stored map keyframes."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.values = self._declare_parameters()
        self.stats = NodeStats()
        self.state_name = "unconfigured"
        self.finalized = threading.Event()  # set by the shutdown transition: main() then ends the process
        self.loaded = None
        self.pipeline = None
        self.map: Optional[NodeMap] = None  # the object map (parameter map_db)
        self.keyframes_rejected = 0
        self.keyframe_counts: Counter = Counter()  # without_camera_info, without_pose, reused, queue_dropped
        self._last_info = None  # latest live camera_info, used when the stamp-matched one is lost
        self.queue = LatestQueue(self.values["queue_size"], self.values["keyframe_capacity"])
        self._stop = threading.Event()
        self._worker: Optional[threading.Thread] = None
        self._subs: List[Any] = []
        self._pubs: Dict[str, Any] = {}
        self._pub_lock = threading.Lock()  # publishing vs deactivating: frames_out counts what was published
        self._label_pub = None
        self._sync_timer = None
        self._live_sync: Optional[StampSynchronizer] = None
        self._kf_sync: Optional[StampSynchronizer] = None
        self._last_image_mono = time.monotonic()
        self._silence_warned = False
        self._summary_t, self._summary_seen = time.monotonic(), Counter()
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_timer = self.create_timer(self.values["diagnostics_period_s"], self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._guard_change_state()

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> Dict[str, Any]:
        values = {}
        for name, p in P.PARAMS.items():
            try:
                values[name] = self.declare_parameter(name, p.default, _descriptor(name, p)).value
            except Exception as exc:  # wrong type or out of range in an override (YAML, --ros-args -p)
                raise ParameterError(f"parameter {name}: {exc}") from None
        try:
            return P.apply(P.defaults(), values)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None

    def _refuse(self, reason: str) -> SetParametersResult:
        self.get_logger().warn(f"refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _on_set_parameters(self, parameters: List[Any]) -> SetParametersResult:
        changes = {prm.name: prm.value for prm in parameters if prm.name in P.PARAMS}
        for name, value in changes.items():
            if not P.PARAMS[name].runtime and self.state_name == "active" and value != self.values[name]:
                return self._refuse(f"{name} is read at configure: set it while the node is unconfigured or "
                                    f"inactive (deactivate first); it is applied at the next configure")
        try:
            new = P.apply(self.values, changes)
        except ValueError as exc:
            return self._refuse(str(exc))
        changed = {k: v for k, v in new.items() if v != self.values.get(k)}
        try:
            self._apply_runtime(changed)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.values = new
        if changed:
            later = [k for k in changed if not P.PARAMS[k].runtime]
            note = f" ({', '.join(later)}: applied at the next configure)" if later else ""
            self.get_logger().info("parameters changed: " + ", ".join(f"{k}={v!r}" for k, v in changed.items())
                                   + note)
        return SetParametersResult(successful=True)

    def _apply_runtime(self, changed: Dict[str, Any]) -> None:
        """Apply the run-time parameters in ``changed`` to the pipeline (ValueError: refused)."""
        pipe = self.pipeline
        if pipe is not None and changed:
            pipe.set_thresholds(**P.threshold_kwargs({k: v for k, v in changed.items() if P.PARAMS[k].runtime}))
            if "f_estimation" in changed:
                pipe.config.estimation.enabled = bool(changed["f_estimation"])
            if "visibility" in changed:
                pipe.config.visibility = bool(changed["visibility"])
            if "score_threshold" in changed and self.state_name == "active":
                self._publish_label_info()
        if "diagnostics_period_s" in changed:
            self._restart_diagnostics(float(changed["diagnostics_period_s"]))

    def _restart_diagnostics(self, period_s: float) -> None:
        self.destroy_timer(self._diag_timer)
        self._diag_timer = self.create_timer(period_s, self._publish_diagnostics)

    def _guard_change_state(self) -> None:
        """Refuse a lifecycle transition the current state does not have (rclpy would raise in the
        service callback and end the process), logging why; note when the node is finalized."""
        srv = getattr(self, "_service_change_state", None)
        if srv is None:
            return
        inner = srv.callback

        def guarded(req: Any, resp: Any) -> Any:
            t = req.transition
            allowed = {tid: label for tid, label, *_ in self._state_machine.available_transitions}
            if (t.label not in allowed.values()) if t.label else (t.id not in allowed):
                self.get_logger().warn(f"refused lifecycle request: transition {t.label or t.id} is not possible in "
                                       f"state "
                                       f"{self._state_machine.current_state[1]} (possible: "
                                       f"{', '.join(allowed.values()) or 'none'})")
                resp.success = False
                return resp
            try:
                return inner(req, resp)
            except RCLError as exc:
                self.get_logger().warn(f"refused lifecycle request {t.label or t.id}: {exc}")
                resp.success = False
                return resp
            finally:
                if self._state_machine.current_state[1] == "finalized":
                    self.finalized.set()
        srv.callback = guarded

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        v = self.values
        log = self.get_logger()
        try:
            import torch

            from ..pipeline import ChangePipeline, load_model

            if v["threads"] > 0:
                torch.set_num_threads(v["threads"])
            self.loaded = load_model(v["model_path"], v["model_config"], v["device"], warn=lambda m: log.warn(m))
            self.pipeline = ChangePipeline(self.loaded.model, P.pipeline_config(v))
            self.pipeline.set_thresholds(**P.threshold_kwargs(v))
            cmap = self.pipeline.config.class_map
            warn = cmap.check_targets(self.loaded.model.cfg.classes) if cmap is not None else None
            if warn:
                log.warn(warn)
            log.info(f"model: {self.loaded.source}, method {self.pipeline.settings.method}; effective {self.pipeline.settings}")
            if v["map_bag"]:
                self._load_map_bag(v["map_bag"])
            if v["map_db"]:
                self.map = NodeMap(v, self.pipeline, self.get_fully_qualified_name(), self._map_log)
                log.info(self.map.describe())
        except Exception as exc:  # a missing/corrupt model, bag or map store: stay unconfigured, say why
            log.error(f"configure failed: {exc}")
            self._free()
            return TransitionCallbackReturn.FAILURE
        out_qos = _qos(v["output_reliability"], v["output_depth"])
        outputs = {**OUTPUT_TYPES, **(MAP_OUTPUT_TYPES if self.map is not None else {})}
        self._pubs = {name: self.create_lifecycle_publisher(t, name, out_qos) for name, t in outputs.items()}
        self._label_pub = self.create_lifecycle_publisher(LabelInfo, "label_info", _qos("reliable", 1, True))
        self.queue = LatestQueue(v["queue_size"], v["keyframe_capacity"])
        self._stop.clear()
        self._worker = threading.Thread(target=self._work, name="objcd-worker", daemon=True)
        self._worker.start()
        self.state_name = "inactive"
        return super().on_configure(state)

    def _load_map_bag(self, path: str) -> None:
        """Keyframes of the map bag, read as far as it can be (a damaged bag gives what is readable; the
        log names the file, what was used and what was lost)."""
        from ..pipeline.frame import Frame
        from ..pipeline.map_bag import load_keyframes, read_keyframes

        v = self.values
        problems: List[str] = []
        frames = read_keyframes(path, v["map_image_topic"], v["map_camera_info_topic"] if v["use_camera_info"]
                                else "", v["map_pose_topic"] if v["use_pose"] else "", v["map_detections_topic"],
                                int(v["sync_tolerance_s"] * 1e9), problems, max_pixels=v["max_image_pixels"],
                                max_chunk_bytes=v["max_chunk_bytes"])

        def noted(items: Any) -> Any:
            for item in items:
                if isinstance(item, Frame):
                    self._note_keyframe_gaps(item, f"map bag {path}")
                yield item

        log = self.get_logger()
        got = load_keyframes(self.pipeline, noted(frames), lambda text: log.warn(f"map bag {path}: {text}"))
        skipped = sum(got.skipped.values())
        self.keyframes_rejected += skipped
        what = (f"map bag {path}: {got.loaded} of {got.loaded + skipped} keyframe images used "
                f"({len(self.pipeline.store)} held)")
        if got.skipped:
            what += "; skipped: " + ", ".join(f"{k} {c}" for k, c in sorted(got.skipped.items()))
        if problems:
            log.warn(f"{what}; the bag is damaged: {'; '.join(problems)}")
        else:
            log.info(what)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        v = self.values
        in_qos = _qos(v["input_reliability"], v["input_depth"])
        kf_qos = _qos("reliable", min(1000, v["keyframe_capacity"]), latched=True)
        tol, timeout = int(v["sync_tolerance_s"] * 1e9), int(v["sync_timeout_s"] * 1e9)
        external = v["detection_source"] == "external"
        live = {}
        kf = {}
        if v["use_camera_info"]:  # the first live frames wait for a first camera_info / pose (grace)
            live["camera_info"], kf["camera_info"] = Stream(grace=True), Stream(wait_if_unseen=True)
        if v["use_pose"]:
            live["pose"], kf["pose"] = Stream(grace=True), Stream(wait_if_unseen=True)
        if external:
            live["detections"], kf["detections"] = Stream(required=True), Stream(required=True)
        self._live_sync = StampSynchronizer(live, tol, timeout, max_pending=max(4, 4 * v["queue_size"]),
                                            grace_ns=max(COMPANION_GRACE_NS, 2 * timeout))
        self._kf_sync = StampSynchronizer(kf, tol, max(timeout, KEYFRAME_WAIT_NS), max_pending=1000)
        compressed = v["input_transport"] == "compressed"
        img_type, suffix = (CompressedImage, COMPRESSED_SUFFIX) if compressed else (Image, "")
        sub = self.create_subscription
        self._subs = [
            sub(img_type, LIVE_TOPICS["image"] + suffix, self._on_live_image, in_qos,
                event_callbacks=self._lost_events()),
            sub(img_type, KEYFRAME_TOPICS["image"] + suffix, self._on_kf_image, kf_qos),
        ]
        for name, typ in (("camera_info", CameraInfo), ("pose", PoseStamped), ("detections", Detection2DArray)):
            if name in live:
                self._subs.append(sub(typ, LIVE_TOPICS[name], self._companion(self._live_sync, name), in_qos))
                self._subs.append(sub(typ, KEYFRAME_TOPICS[name], self._companion(self._kf_sync, name), kf_qos))
        self._last_image_mono, self._silence_warned = time.monotonic(), False
        self._sync_timer = self.create_timer(0.05, self._poll_sync)
        if self.map is not None:
            self.map.start()
            self.get_logger().info(f"map: live drive {self.map.drive_id}"
                                   + (" (written to the store)" if v["map_db_write"] else ""))
        ret = super().on_activate(state)
        self.state_name = "active"
        self._publish_label_info()
        return ret

    def _publish_label_info(self) -> None:
        """Latched vision_msgs/LabelInfo: the model's classes and the effective score threshold."""
        if self._label_pub is None or self.pipeline is None or self.loaded is None:
            return
        self._label_pub.publish(convert.label_info_msg(
            self.loaded.model.cfg.classes, convert.header_msg(self.get_clock().now().nanoseconds, ""),
            self.pipeline.settings.score_threshold))

    def _lost_events(self) -> Any:
        """Count images the middleware reports lost on the way (they never reach a callback)."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        def lost(info: Any) -> None:
            with self.stats.lock:
                self.stats.missing_companions["image_lost_in_transport"] += int(info.total_count_change)
        return SubscriptionEventCallbacks(message_lost=lost, use_default_callbacks=False)

    def _drop_subscriptions(self) -> None:
        for s in self._subs:
            self.destroy_subscription(s)
        self._subs = []
        if self._sync_timer is not None:
            self.destroy_timer(self._sync_timer)
            self._sync_timer = None
        for _ in self.queue.clear():
            self._skip(SkipReason.INACTIVE, "deactivated before it was processed", log=False)
        # frames still waiting for their companions would vanish with the synchroniser
        # (on_activate makes a new one): counted, so frames_in = frames_out + skipped holds
        if self._live_sync is not None:
            for _ in range(self._live_sync.discard()):
                self._skip(SkipReason.INACTIVE, "deactivated while waiting for its companions", log=False)
        if self._kf_sync is not None:
            n = self._kf_sync.discard()
            if n:
                self.keyframes_rejected += n
                self.get_logger().warn(f"{n} keyframe(s) skipped: deactivated while waiting for their companions")

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._drop_subscriptions()
        self._end_map_drive()
        with self._pub_lock:  # no frame is between "publisher active?" and publish() while they deactivate
            self.state_name = "inactive"
            return super().on_deactivate(state)

    def _map_log(self, level: str, text: str) -> None:
        log = self.get_logger()
        {"error": log.error, "warn": log.warn, "info": log.info}.get(level, log.debug)(text)

    def _end_map_drive(self) -> None:
        """The activation's live drive ends: its last evidence (and candidate new objects) written."""
        if self.map is not None:
            self.map.stop()

    def _free(self) -> None:
        self._stop.set()
        self.queue.close()
        if self._worker is not None:
            self._worker.join(timeout=10)
            self._worker = None
        if self.map is not None:
            self.map.stop()
            self.map = None
        self.queue = LatestQueue(self.values["queue_size"])
        for pub in list(self._pubs.values()) + ([self._label_pub] if self._label_pub else []):
            self.destroy_lifecycle_publisher(pub)
        self._pubs, self._label_pub = {}, None
        if self.pipeline is not None:
            self.pipeline.close()
        self.pipeline, self.loaded = None, None

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._free()
        self.state_name = "unconfigured"
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._drop_subscriptions()
        self._end_map_drive()
        self._free()
        self.state_name = "finalized"
        self.get_logger().info("shutdown: the process ends")
        return super().on_shutdown(state)

    def close(self) -> None:
        """Before the process ends: stop the inputs and the worker, flush the map, log the skip totals."""
        self._drop_subscriptions()
        self._end_map_drive()
        self._free()
        self._log_skip_summary(final=True)

    # ------------------------------------------------------------------ callbacks
    def _on_live_image(self, msg: Any) -> None:
        self.stats.inputs.tick()
        self._last_image_mono = time.monotonic()
        sync = self._live_sync
        if sync is not None:
            self._enqueue(sync.add_master(messages.stamp_ns(msg.header), msg, time.monotonic_ns()))

    def _on_kf_image(self, msg: Any) -> None:
        sync = self._kf_sync
        if sync is not None:
            self._enqueue_keyframes(sync.add_master(messages.stamp_ns(msg.header), msg, time.monotonic_ns()))

    def _companion(self, sync: StampSynchronizer, name: str):
        live = sync is self._live_sync

        def cb(msg: Any) -> None:
            em = sync.add(name, messages.stamp_ns(msg.header), msg, time.monotonic_ns())
            self._enqueue(em) if live else self._enqueue_keyframes(em)
        return cb

    def _poll_sync(self) -> None:
        now = time.monotonic_ns()
        if self._live_sync is not None:
            self._enqueue(self._live_sync.poll(now))
        if self._kf_sync is not None:
            self._enqueue_keyframes(self._kf_sync.poll(now))

    def _enqueue(self, emissions: List[Emission]) -> None:
        for em in emissions:
            for _ in self.queue.put(("live", em)):
                self._skip(SkipReason.QUEUE_DROPPED, "a newer frame arrived first", log=False)

    def _enqueue_keyframes(self, emissions: List[Emission]) -> None:
        for em in emissions:
            for _ in self.queue.put_priority(("keyframe", em)):
                self.keyframes_rejected += 1
                self.keyframe_counts["queue_dropped"] += 1
                self.get_logger().warn(f"keyframe skipped: more than keyframe_capacity "
                                       f"({self.queue.priority_max}) keyframes waiting to be encoded; the oldest "
                                       f"waiting one is dropped (counted in keyframes_queue_dropped)",
                                       throttle_duration_sec=2.0)

    # ------------------------------------------------------------------ worker
    def _skip(self, reason: SkipReason, detail: str, stamp: Optional[int] = None, log: bool = True) -> None:
        with self.stats.lock:
            self.stats.skipped[reason.value] += 1
            self.stats.last_skip = f"{reason.value}: {detail}"
        if log:
            when = "" if stamp is None else f" {stamp // 10**9}.{stamp % 10**9:09d}"
            self.get_logger().warn(f"frame{when} skipped: {reason.value}: {detail}", throttle_duration_sec=2.0)

    def _work(self) -> None:
        while not self._stop.is_set():
            job = self.queue.get(timeout=0.2)
            if job is None:
                continue
            kind, em = job
            try:
                self._keyframe(em) if kind == "keyframe" else self._live(em)
            except Exception as exc:  # never let one frame stop the worker
                if kind == "keyframe":  # not a live frame: frames_in = frames_out + skipped is for live ones
                    self.keyframes_rejected += 1
                    self.get_logger().error(f"keyframe skipped: {SkipReason.MODEL_ERROR.value}: "
                                            f"{type(exc).__name__}: {exc}")
                else:
                    self._skip(SkipReason.MODEL_ERROR, f"{type(exc).__name__}: {exc}", em.stamp_ns)

    def _frame(self, em: Emission, live: bool = False):
        c = em.companions
        info = c.get("camera_info")
        if live:
            if info is not None:
                self._last_info = info
            elif "camera_info" in em.missing and getattr(self, "_last_info", None) is not None:
                info = self._last_info  # K rarely changes: the latest one rather than none
                with self.stats.lock:
                    self.stats.missing_companions["camera_info_reused"] += 1
        return messages.frame_from_msgs(em.master, info, c.get("pose"), c.get("detections"),
                                        self.values["max_image_pixels"])

    def _keyframe(self, em: Emission) -> None:
        pipe = self.pipeline
        if pipe is None:
            return
        if not em.complete:
            self.keyframes_rejected += 1
            self.get_logger().warn(f"keyframe skipped: {SkipReason.UNPAIRED.value}: no {', '.join(em.missing_required)}")
            return
        try:
            frame = self._frame(em)
        except InputError as exc:
            self.keyframes_rejected += 1
            self.get_logger().warn(f"keyframe skipped: {exc.reason.value}: {exc}")
            return
        res = pipe.add_keyframe(frame)
        if not res.ok:
            self.keyframes_rejected += 1
            self.get_logger().warn(f"keyframe skipped: {res}")
        elif res.reused:  # e.g. latched keyframes delivered again after re-activation: not encoded again
            self.keyframe_counts["reused"] += 1
        else:
            self._note_keyframe_gaps(frame, "keyframe topics")
            self.get_logger().info(f"keyframe {res.keyframe_id}: {len(res.object_ids)} objects "
                                   f"({len(pipe.store)} held)")
            self._warn_evictions()

    def _note_keyframe_gaps(self, frame: Any, where: str) -> None:
        """Count and log a keyframe accepted without the camera_info / pose the node is configured to use."""
        v = self.values
        gaps = [n for n, used, have in (("camera_info", v["use_camera_info"], frame.K is not None),
                                        ("pose", v["use_pose"], frame.pose is not None)) if used and not have]
        for n in gaps:
            self.keyframe_counts[f"without_{n}"] += 1
        if gaps:
            self.get_logger().warn(f"keyframe {frame.frame_id}@{frame.stamp_ns} ({where}) has no {' and no '.join(gaps)}:"
                                   f" kept, but live frames compared with it get no pose-based F / visibility "
                                   f"(counted in keyframes_without_*)", throttle_duration_sec=2.0)

    def _warn_evictions(self) -> None:
        """Once per pipeline: say that keyframe_capacity is reached and old keyframes are dropped."""
        text = self.pipeline.eviction_warning() if self.pipeline is not None else None
        if text:
            self.get_logger().warn(text)

    def _live(self, em: Emission) -> None:
        t_pick = time.monotonic_ns()
        pipe = self.pipeline
        if pipe is None or self.state_name != "active":
            self._skip(SkipReason.INACTIVE, f"node is {self.state_name}", em.stamp_ns, log=False)
            return
        if not em.complete:
            self._skip(SkipReason.UNPAIRED, f"no {', '.join(em.missing_required)} with this stamp", em.stamp_ns)
            return
        with self.stats.lock:
            for name in em.missing + em.unseen:  # waited for in vain, or never received at all
                self.stats.missing_companions[name] += 1
        try:
            frame = self._frame(em, live=True)
        except InputError as exc:
            self._skip(exc.reason, str(exc), em.stamp_ns)
            return
        out, view = process_with_view(pipe, frame) if self.map is not None else (pipe.process(frame), None)
        if not out.ok:
            self._skip(out.reason, out.detail, em.stamp_ns)
            return
        kf = pipe.store.get(out.keyframe.keyframe_id)
        raw, jpeg = self._debug_wanted() if kf is not None else (False, False)
        msgs = convert.result_msgs(out, frame.image, kf.frame.image if kf else None, debug=raw or jpeg,
                                   debug_raw=raw, debug_jpeg_quality=self.values["debug_jpeg_quality"] if jpeg else 0,
                                   change_probability=convert.scores_are_probabilities(self.loaded.model))
        if self.map is not None:
            pose = em.companions.get("pose")
            msgs.update(self.map.frame_msgs(frame, out, view, msgs["changes"].header,
                                            pose.header.frame_id if pose is not None else "",
                                            self._pubs["map_markers"].get_subscription_count() > 0))
        if not self._publish(msgs):
            self._skip(SkipReason.INACTIVE, "deactivated while it was processed", em.stamp_ns, log=False)
            return
        t_done = time.monotonic_ns()
        latency = (t_done - em.received_ns) / 1e6
        with self.stats.lock:
            self.stats.outputs.tick()
            self.stats.latencies_ms.append(latency)
            self.stats.parts_ms["sync"].append((em.emitted_ns - em.received_ns) / 1e6)
            self.stats.parts_ms["queue"].append((t_pick - em.emitted_ns) / 1e6)
            self.stats.parts_ms["work"].append((t_done - t_pick) / 1e6)
            self.stats.last_f_source = out.f_source.name
            self.stats.last_inliers = out.inliers

    def _unmapped_total(self) -> int:
        """External detections whose class id the class_map does not name (see pipeline.class_map)."""
        cm = self.pipeline.config.class_map if self.pipeline is not None else None
        return cm.unmapped_total if cm is not None else 0

    def _debug_wanted(self) -> tuple:
        """(raw, jpeg): which debug views someone subscribes to (rendered only then)."""
        if not self.values["publish_debug_image"]:
            return False, False
        return (self._pubs["debug_image"].get_subscription_count() > 0,
                self._pubs["debug_image/compressed"].get_subscription_count() > 0)

    def _publish(self, msgs: Dict[str, Any]) -> bool:
        """Publish one frame's outputs, unless the publishers are (being) deactivated."""
        with self._pub_lock:
            if self.state_name != "active" or not all(self._pubs[n].is_activated for n in msgs):
                return False
            for name, msg in msgs.items():
                self._pubs[name].publish(msg)
            return True

    # ------------------------------------------------------------------ diagnostics
    def _check_input_silence(self) -> str:
        """'' or, when active and no image arrived for no_image_warn_s, what to warn about (logged once)."""
        limit = float(self.values["no_image_warn_s"])
        if self.state_name != "active" or limit <= 0 or not self._subs:
            return ""
        idle = time.monotonic() - self._last_image_mono
        if idle < limit:
            self._silence_warned = False
            return ""
        text = f"no image on {self._subs[0].topic_name} for {idle:.0f} s"
        if not self._silence_warned:
            self._silence_warned = True
            self.get_logger().warn(f"{text}: is the camera running, and on this topic? (a camera driver's topic is "
                                   f"mapped with -r {LIVE_TOPICS['image']}:=/its/image_raw; docs/node.md)")
        return text

    def _log_skip_summary(self, final: bool = False) -> None:
        """Log every skip counted since the last summary, by reason (the per-frame warnings are throttled)."""
        now = time.monotonic()
        if not final and now - self._summary_t < SKIP_SUMMARY_S:
            return
        with self.stats.lock:
            total = Counter(self.stats.skipped)
        new = total - self._summary_seen
        span = now - self._summary_t
        self._summary_t, self._summary_seen = now, total
        if new:
            self.get_logger().warn(f"frames skipped in the last {span:.0f} s: "
                                   + ", ".join(f"{k} {n}" for k, n in sorted(new.items()))
                                   + f" (since start: {sum(total.values())})")
        if final:
            self.get_logger().info("frames in total: in %d, out %d, skipped %d (%s)" % (
                self.stats.inputs.total, self.stats.outputs.total, sum(total.values()),
                ", ".join(f"{k} {n}" for k, n in sorted(total.items())) or "none"))

    def _publish_diagnostics(self) -> None:
        self._log_skip_summary()
        silence = self._check_input_silence()
        s = self.stats
        lat = s.latency_percentiles()
        parts = {k: s.latency_percentiles(k)["p50"] for k in ("sync", "queue", "work")}
        pipe = self.pipeline
        with s.lock:
            skipped = dict(s.skipped)
            missing = dict(s.missing_companions)
            kv = {"state": self.state_name,
                  "model": self.loaded.source if self.loaded else "(none)",
                  "model_trained": str(bool(self.loaded and self.loaded.trained)).lower(),
                  "input_rate_hz": f"{s.inputs.rate():.2f}", "output_rate_hz": f"{s.outputs.rate():.2f}",
                  "frames_in": str(s.inputs.total), "frames_out": str(s.outputs.total),
                  "latency_p50_ms": f"{lat['p50']:.1f}", "latency_p95_ms": f"{lat['p95']:.1f}",
                  "latency_sync_p50_ms": f"{parts['sync']:.1f}", "latency_queue_p50_ms": f"{parts['queue']:.1f}",
                  "latency_work_p50_ms": f"{parts['work']:.1f}",
                  "queue_drops": str(skipped.get(SkipReason.QUEUE_DROPPED.value, 0)),
                  "keyframes_held": str(len(pipe.store) if pipe else 0),
                  "keyframes_rejected": str(self.keyframes_rejected),
                  "keyframes_evicted": str(pipe.store.evicted if pipe else 0),
                  "keyframes_encoded": str(pipe.keyframes_encoded if pipe else 0),
                  "keyframes_waiting": str(self.queue.priority_len()),
                  "keyframes_memory_mb": f"{(pipe.store.nbytes if pipe else 0) / 2**20:.1f}",
                  "no_image_for_s": silence.rsplit(" for ", 1)[-1][:-2] if silence else "0",
                  "unknown_class_detections": str(pipe.unknown_class_detections if pipe else 0),
                  "unmapped_class_detections": str(self._unmapped_total()),
                  "clipped_detections": str(pipe.clipped_detections if pipe else 0),
                  "f_source": s.last_f_source, "f_inliers": str(s.last_inliers),
                  "skipped_total": str(sum(skipped.values())), "last_skip": s.last_skip}
        if self.map is not None:
            kv.update(self.map.diagnostics())
        for r in SkipReason:
            kv[f"skipped_{r.value}"] = str(skipped.get(r.value, 0))
        for name, n in missing.items():
            kv[f"missing_{name}"] = str(n)
        for name in ("without_camera_info", "without_pose", "reused", "queue_dropped"):
            kv[f"keyframes_{name}"] = str(self.keyframe_counts[name])
        st = DiagnosticStatus(name=f"{self.get_name()}: change detection", hardware_id=self.get_fully_qualified_name())
        if self.state_name == "active" and self.loaded is not None and self.loaded.trained and not skipped \
                and not silence:
            st.level, st.message = DiagnosticStatus.OK, "running"
        elif self.state_name != "active":
            st.level, st.message = DiagnosticStatus.WARN, f"not active ({self.state_name})"
        elif silence:
            st.level, st.message = DiagnosticStatus.WARN, silence
        elif self.loaded is not None and not self.loaded.trained:
            st.level, st.message = DiagnosticStatus.WARN, "running an UNTRAINED model (wiring only)"
        else:
            st.level, st.message = DiagnosticStatus.WARN, f"frames skipped: {sum(skipped.values())}"
        st.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self._diag_pub.publish(arr)


def _autostart(node: ChangeNode) -> None:
    if node.trigger_configure() == TransitionCallbackReturn.SUCCESS:
        node.trigger_activate()
    else:
        node.get_logger().error("autostart: configure failed; the node stays unconfigured "
                                "(fix the parameters, then configure through ~/change_state)")


def _spin(node: ChangeNode, stop: threading.Event) -> None:
    """Run the node until SIGINT / SIGTERM (``stop``) or the shutdown transition; then close it
    while the ROS context is still valid (so no publisher or timer sees it torn down)."""
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not stop.is_set() and not node.finalized.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.close()
        executor.remove_node(node)
        node.destroy_node()


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``ros2 run objcd_ros change_node``: exit 0 on SIGINT / SIGTERM and after the
    shutdown transition, 2 on refused parameters; ``--help`` prints the usage and starts nothing."""
    argv = list(sys.argv if argv is None else argv)
    if wants_help(argv[1:]):
        try:
            print(usage_text(), flush=True)
        except BrokenPipeError:
            from ..cli import quiet_broken_pipe

            return quiet_broken_pipe()
        return 0
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):  # ours, not rclpy's: the node is closed before the context
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    try:
        try:
            node = ChangeNode()
        except ParameterError as exc:
            print(f"change_node: {exc}", file=sys.stderr)
            return 2
        if node.values["autostart"] and not stop.is_set():
            _autostart(node)
        _spin(node, stop)
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
