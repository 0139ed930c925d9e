"""``objcd replay``: a recorded drive through the same ChangePipeline as change_node, into a bag.

Keyframes come from the map bag (or the drive bag itself), live frames from the drive
bag's image / camera_info / pose (/ external detections) topics, paired by header
stamp like the node (exact, or nearest within ``sync_tolerance_s``). Frames become
``Frame``s with ``objcd_ros.pipeline.messages``, run through ``ChangePipeline.process``,
and the node's output messages (built by the same converters, serialized with
``rclpy.serialization``) are written with the live image's stamp as bag time into an
MCAP (or sqlite3) bag with rosbags, under the node's topic names. A frame that gives
no result is counted by reason and recorded as a ``/diagnostics`` message with its
stamp, so ``frames read = processed + skipped`` and the bag accounts for every one.
A damaged input bag is read as far as it can be; the images of an MCAP chunk that
fails its CRC check are ``bad_chunk`` skips at their bag time (the reader names the
chunk in its problem line); the output bag is always closed properly. Also writes
the change report (JSON Lines, see ``report``).
"""
from __future__ import annotations

import bisect
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from ..bags.reader import BagReader, LostMessage
from ..report.changes import ReportBuilder, frame_from_msg, write_report

OUTPUT_TOPICS = {  # node topic (root namespace) -> message type
    "/detections": "vision_msgs/msg/Detection2DArray",
    "/keyframe_detections": "vision_msgs/msg/Detection2DArray",
    "/changes": "objcd_msgs/msg/ObjectChangeArray",
    "/change_mask": "sensor_msgs/msg/Image",
    "/keyframe_change_mask": "sensor_msgs/msg/Image",
    "/debug_image": "sensor_msgs/msg/Image",
    "/label_info": "vision_msgs/msg/LabelInfo",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
LIVE_DEFAULTS = ("/camera/image_raw", "/camera/camera_info", "/camera/pose")


@dataclass
class ReplayOptions:
    drive: str
    out: str
    map: Optional[str] = None  # None: keyframes from the drive bag
    params: Optional[str] = None  # config/change_node.yaml
    image_topic: str = LIVE_DEFAULTS[0]
    camera_info_topic: str = LIVE_DEFAULTS[1]  # "" = none
    pose_topic: str = LIVE_DEFAULTS[2]  # "" = none
    detections_topic: str = ""  # live external detections (detection_source external)
    storage: str = "mcap"
    report: Optional[str] = None  # default: OUT.report.jsonl beside the output bag
    ground_truth: Optional[str] = None  # named in the report header (default: ground_truth.json beside the drive)
    vote_k: int = 3
    vote_n: int = 5
    overrides: Dict[str, Any] = field(default_factory=dict)  # parameter values over the YAML's
    model: Any = None  # a ready model (tests); None: load as the node does (model_path / default)


@dataclass
class ReplaySummary:
    frames_read: int = 0
    processed: int = 0
    skipped: Counter = field(default_factory=Counter)
    keyframes: int = 0
    keyframes_skipped: Counter = field(default_factory=Counter)
    keyframes_evicted: int = 0  # of the loaded keyframes, dropped (oldest first) beyond keyframe_capacity
    statuses: Counter = field(default_factory=Counter)
    f_sources: Counter = field(default_factory=Counter)
    ms_per_frame: List[float] = field(default_factory=list)  # pipeline total per processed frame
    wall_s: float = 0.0
    loop_s: float = 0.0  # live frames only: reading, converting, the pipeline, writing
    messages_written: int = 0
    problems: List[str] = field(default_factory=list)
    model: str = ""
    out: str = ""
    report: str = ""
    drive_span_s: float = 0.0  # recorded duration of the live frames

    @property
    def accounted(self) -> bool:
        return self.frames_read == self.processed + sum(self.skipped.values())

    def as_dict(self) -> Dict[str, Any]:
        ms = np.asarray(self.ms_per_frame) if self.ms_per_frame else np.zeros(0)
        return {"frames_read": self.frames_read, "processed": self.processed,
                "skipped": dict(sorted(self.skipped.items())), "keyframes": self.keyframes,
                "keyframes_skipped": dict(sorted(self.keyframes_skipped.items())),
                "keyframes_evicted": self.keyframes_evicted,
                "statuses": dict(sorted(self.statuses.items())), "f_sources": dict(sorted(self.f_sources.items())),
                "ms_per_frame_mean": float(ms.mean()) if ms.size else None,
                "ms_per_frame_p50": float(np.median(ms)) if ms.size else None,
                "wall_s": self.wall_s, "loop_s": self.loop_s, "messages_written": self.messages_written, "problems": self.problems,
                "model": self.model, "out": self.out, "report": self.report, "drive_span_s": self.drive_span_s}

    def format(self) -> str:
        d = self.as_dict()
        skipped = ", ".join(f"{k} {v}" for k, v in d["skipped"].items()) or "none"
        st = ", ".join(f"{k} {v}" for k, v in d["statuses"].items()) or "none"
        per = (f"{d['ms_per_frame_mean']:.0f} ms/frame in the pipeline (p50 {d['ms_per_frame_p50']:.0f})"
               if d["ms_per_frame_mean"] is not None else "no frame processed")
        wall = self.loop_s / max(1, self.frames_read) * 1000
        lines = [f"frames read {self.frames_read}: processed {self.processed}, skipped "
                 f"{sum(self.skipped.values())} ({skipped})",
                 f"keyframes loaded {self.keyframes}" + (
                     f", skipped {dict(self.keyframes_skipped)}" if self.keyframes_skipped else "") + (
                     f", evicted {self.keyframes_evicted} (oldest first, beyond keyframe_capacity; "
                     f"{self.keyframes - self.keyframes_evicted} held)" if self.keyframes_evicted else ""),
                 f"object statuses over all frames: {st}",
                 f"time: {per}; {wall:.0f} ms/frame with reading and writing ({self.frames_read / max(self.loop_s, 1e-9):.1f}"
                 f" frames/s; the drive spans {self.drive_span_s:.1f} s); {self.wall_s:.1f} s in all",
                 f"output: {self.out} ({self.messages_written} messages); report: {self.report}"]
        if self.problems:
            lines += [f"problem: {p}" for p in self.problems]
        return "\n".join(lines)


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


class _Companions:
    """Messages of one topic by header stamp; ``find(ns)`` exact or nearest within the tolerance."""

    def __init__(self, items: List[tuple[int, Any]], tol_ns: int) -> None:
        items.sort(key=lambda x: x[0])
        self.stamps = [s for s, _ in items]
        self.msgs = [m for _, m in items]
        self.tol = tol_ns

    def __len__(self) -> int:
        return len(self.stamps)

    def find(self, ns: int) -> Any:
        i = bisect.bisect_left(self.stamps, ns)
        best, best_d = None, None
        for j in (i - 1, i):
            if 0 <= j < len(self.stamps):
                d = abs(self.stamps[j] - ns)
                if d <= self.tol and (best_d is None or d < best_d):
                    best, best_d = self.msgs[j], d
        return best


def _companions(path: str, topics: List[str], tol_ns: int, problems: List[str]) -> Dict[str, _Companions]:
    """Small per-frame messages (camera_info, pose, detections) of a bag, by topic."""
    topics = [t for t in topics if t]
    out: Dict[str, List[tuple[int, Any]]] = {t: [] for t in topics}
    if not topics:
        return {}
    with BagReader(path, topics) as r:
        for m in r.messages():
            try:
                msg = r.deserialize(m)
                out[m.topic].append((_stamp(msg), msg))
            except ValueError as exc:
                problems.append(str(exc))
        if r.problem:
            problems.append(r.problem)
    return {t: _Companions(v, tol_ns) for t, v in out.items() if v}


class _FrameSource:
    """Frames of one camera in a bag: images streamed, companions paired by stamp."""

    def __init__(self, path: str, image: str, info: str, pose: str, dets: str, values: Dict[str, Any],
                 problems: List[str], required: tuple = ()) -> None:
        self.path, self.image_topic, self.problems, self.required = path, image, problems, set(required)
        tol = int(round(float(values["sync_tolerance_s"]) * 1e9))
        wanted = [info if values["use_camera_info"] else "", pose if values["use_pose"] else "", dets]
        self.info_t, self.pose_t, self.dets_t = wanted
        self.comp = _companions(path, wanted, tol, problems)
        self.reader = BagReader(path, [image])
        if image not in self.reader.topics:
            have = ", ".join(sorted(BagReader(path).topics)) or "none"
            raise ValueError(f"{path}: no image topic {image} (topics: {have})")
        self.count = self.reader.topics[image].count

    def frames(self):
        """(stamp_ns, Frame or (SkipReason, detail), image message or None) per image message."""
        from ..pipeline.skip import InputError, SkipReason
        from ..pipeline.messages import frame_from_msgs

        for m in self.reader.messages(lost=True):
            if isinstance(m, LostMessage):  # in a bad MCAP chunk: counted and logged, never used
                yield m.timestamp, (SkipReason.BAD_CHUNK, m.why), None
                continue
            try:
                img = self.reader.deserialize(m)
            except ValueError as exc:
                yield m.timestamp, (SkipReason.BAD_IMAGE, str(exc)), None
                continue
            ns = _stamp(img)
            # like the node's synchroniser: a companion found by stamp is used, a missing one is
            # left out (the frame goes on without it) unless it is required (external detections)
            parts = {}
            missing = []
            for key, topic in (("camera_info", self.info_t), ("pose", self.pose_t), ("detections", self.dets_t)):
                if not topic:
                    continue
                parts[key] = self.comp[topic].find(ns) if topic in self.comp else None
                if parts[key] is None and key in self.required:
                    missing.append(topic)
            if missing:
                yield ns, (SkipReason.UNPAIRED, f"no {', '.join(missing)} within the sync tolerance"), img
                continue
            try:
                yield ns, frame_from_msgs(img, parts.get("camera_info"), parts.get("pose"),
                                          parts.get("detections")), img
            except InputError as exc:
                yield ns, (exc.reason, str(exc)), img
            except ValueError as exc:  # Frame checks
                yield ns, (SkipReason.BAD_IMAGE, str(exc)), img
        if self.reader.problem:
            self.problems.append(self.reader.problem)
        self.reader.close()


class _Out:
    """The output bag: rclpy messages serialized with rclpy, written with rosbags."""

    def __init__(self, path: str, storage: str) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        from ..bags.typestore import typestore

        p = Path(path)
        if p.exists():
            raise ValueError(f"{p} exists already; rosbag2 output must be a new folder")
        if storage not in ("mcap", "sqlite3"):
            raise ValueError(f"storage must be mcap or sqlite3, got {storage!r}")
        self.ts = typestore()
        self.writer = Writer(p, version=9,
                             storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self.writer.open()
        self.conns: Dict[str, Any] = {}
        self.count = 0

    def write(self, topic: str, ns: int, msg: Any) -> None:
        from rclpy.serialization import serialize_message

        c = self.conns.get(topic)
        if c is None:
            c = self.conns[topic] = self.writer.add_connection(topic, OUTPUT_TOPICS[topic], typestore=self.ts)
        self.writer.write(c, ns, serialize_message(msg))
        self.count += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _skip_msg(ns: int, frame_id: str, reason: str, detail: str) -> Any:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from ..ros.convert import header_msg

    arr = DiagnosticArray()
    arr.header = header_msg(ns, frame_id)
    st = DiagnosticStatus()
    st.level = DiagnosticStatus.WARN
    st.name = "change_node: skipped frame"
    st.hardware_id = frame_id
    st.message = f"{reason}: {detail}" if detail else reason
    st.values = [KeyValue(key="reason", value=reason), KeyValue(key="stamp_ns", value=str(ns))]
    arr.status = [st]
    return arr


def load_values(opts: ReplayOptions) -> Dict[str, Any]:
    from ..pipeline import params as P

    values = P.load_yaml(opts.params) if opts.params else P.defaults()
    for name, value in opts.overrides.items():
        err = P.validate(name, value)
        if err:
            raise ValueError(err)
        values[name] = P.normalize(name, value)
    err = P.check_all(values)
    if err:
        raise ValueError(err)
    return values


def replay(opts: ReplayOptions, progress: bool = True,
           log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> ReplaySummary:
    """Run the drive through the pipeline into ``opts.out``; returns the summary (the bag is always closed)."""
    from ..pipeline import ChangePipeline, load_model
    from ..pipeline import params as P
    from ..ros.convert import header_msg, label_info_msg, result_msgs

    values = load_values(opts)
    for p in (opts.drive, opts.map):
        if p and not Path(p).exists():
            raise FileNotFoundError(f"{p}: no such bag")
    if values["input_transport"] == "compressed" and opts.image_topic == LIVE_DEFAULTS[0]:
        opts.image_topic = LIVE_DEFAULTS[0] + "/compressed"
    external = values["detection_source"] == "external"
    if external and not opts.detections_topic:
        raise ValueError("detection_source is external: give the live detections topic (--detections-topic)")
    summ = ReplaySummary(out=str(opts.out))
    report_path = Path(opts.report) if opts.report else Path(str(opts.out).rstrip("/") + ".report.jsonl")
    summ.report = str(report_path)
    t_wall = time.perf_counter()
    out = _Out(opts.out, opts.storage)  # first: whatever happens next, a valid bag is left behind
    pipe = None
    try:
        if opts.model is not None:  # a ready model (tests, benchmarks): the method parameter still applies
            model, summ.model = opts.model, "given model"
            if values["method"]:
                model.cfg.method = model.matcher.method = values["method"]
        else:
            lm = load_model(values["model_path"], values["model_config"], values["device"], values["method"],
                            warn=log)
            model, summ.model = lm.model, lm.source
        pipe = ChangePipeline(model, P.pipeline_config(values))
        pipe.set_thresholds(**P.threshold_kwargs(values))
        # keyframes
        map_bag = opts.map or opts.drive
        try:
            ksrc = _FrameSource(map_bag, values["map_image_topic"], values["map_camera_info_topic"],
                                values["map_pose_topic"], values["map_detections_topic"] if external else "",
                                values, summ.problems)
        except ValueError as exc:
            if opts.map or "no image topic" not in str(exc):
                raise
            raise ValueError(f"{exc}; keyframes: give --map MAP_BAG or set map_image_topic") from None
        for ns, fr, _ in ksrc.frames():
            if isinstance(fr, tuple):
                summ.keyframes_skipped[fr[0].value] += 1
                continue
            kf = pipe.add_keyframe(fr)
            if kf.ok:
                summ.keyframes += 1
                if pipe.store.evicted and not summ.keyframes_evicted:
                    log(f"warning: keyframe_capacity {pipe.store.capacity} reached: the oldest keyframes are "
                        f"evicted and live frames cannot use them (raise keyframe_capacity to keep them all)")
                summ.keyframes_evicted = pipe.store.evicted
            else:
                summ.keyframes_skipped[kf.reason.value] += 1
        cfg = model.cfg
        # live frames
        src = _FrameSource(opts.drive, opts.image_topic, opts.camera_info_topic, opts.pose_topic,
                           opts.detections_topic if external else "", values, summ.problems,
                           required=("detections",))
        rb = ReportBuilder(opts.vote_k, opts.vote_n)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=max(0, src.count), unit="frame", file=sys.stderr, desc="replay", leave=False)
        first_ns = last_ns = None
        debug = bool(values["publish_debug_image"])
        t_loop = time.perf_counter()
        for ns, fr, img in src.frames():
            summ.frames_read += 1
            first_ns = ns if first_ns is None else min(first_ns, ns)
            last_ns = ns if last_ns is None else max(last_ns, ns)
            frame_id = str(img.header.frame_id) if img is not None else ""
            if summ.frames_read == 1:  # like the node's latched label_info, once, before the first result
                out.write("/label_info", ns, label_info_msg(cfg.classes, header_msg(ns, frame_id),
                                                            float(cfg.score_threshold)))
            if isinstance(fr, tuple):
                reason, detail = fr[0].value, fr[1]
            else:
                res = pipe.process(fr)
                if res.ok:
                    kf = pipe.store.get(res.keyframe.keyframe_id)
                    msgs = result_msgs(res, fr.image, kf.frame.image if kf is not None else None, debug=debug)
                    for topic, msg in msgs.items():
                        out.write("/" + topic, ns, msg)
                    summ.processed += 1
                    summ.ms_per_frame.append(float(res.timings_ms.get("total", 0.0)))
                    summ.f_sources[res.f_source.name] += 1
                    summ.statuses.update(c.status.name for c in res.change.changes)
                    rb.add(frame_from_msg(msgs["changes"]))
                    reason = None
                else:
                    reason, detail = res.reason.value, res.detail
            if reason is not None:
                summ.skipped[reason] += 1
                out.write("/diagnostics", ns, _skip_msg(ns, frame_id, reason, detail))
            if bar is not None:
                bar.update(1)
        summ.loop_s = time.perf_counter() - t_loop
        if bar is not None:
            bar.close()
        summ.drive_span_s = (last_ns - first_ns) / 1e9 if first_ns is not None else 0.0
        gt = opts.ground_truth
        if gt is None and (Path(opts.drive).parent / "ground_truth.json").is_file():
            gt = str(Path(opts.drive).parent / "ground_truth.json")
        header = {"frames": summ.processed, "k": opts.vote_k, "n": opts.vote_n,
                  "drive_bag": str(Path(opts.drive).resolve()), "map_bag": str(Path(map_bag).resolve()),
                  "output_bag": str(Path(opts.out).resolve()), "model": summ.model,
                  "ground_truth": str(Path(gt).resolve()) if gt else "",
                  "topics": {"live_image": opts.image_topic, "keyframe_image": values["map_image_topic"],
                             "change_mask": "/change_mask", "keyframe_change_mask": "/keyframe_change_mask",
                             "changes": "/changes"}}
        write_report(report_path, rb.records(), header)
    finally:
        out.close()
        if pipe is not None:
            pipe.close()
        summ.messages_written = out.count
        summ.wall_s = time.perf_counter() - t_wall
    return summ
