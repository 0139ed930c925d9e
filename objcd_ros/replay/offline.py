"""``objcd replay``: a recorded drive through the same ChangePipeline as change_node, into a bag.

Keyframes come from the map bag (or the drive bag itself), live frames from the drive
bag's image / camera_info / pose (/ external detections) topics, paired by header
stamp like the node (exact, or nearest within ``sync_tolerance_s``). Frames become
``Frame``s with ``objcd_ros.pipeline.messages``, run through ``ChangePipeline.process``,
and the node's output messages (built by the node's converters, ``ros.convert``, as
rosbags typestore messages and serialized with that typestore: no rclpy and no ROS
message package is imported) are written with the live image's stamp as bag time into
an MCAP (or sqlite3) bag with rosbags, under the node's topic names. A frame that gives
no result is counted by reason and recorded as a ``/diagnostics`` message with its
stamp, so ``frames read = processed + skipped`` and the bag accounts for every one.
A damaged input bag is read as far as it can be; the images of an MCAP chunk that
fails its CRC check are ``bad_chunk`` skips at their bag time (the reader names the
chunk in its problem line); the output bag is always closed properly. Also writes
the change report (JSON Lines, see ``report``).
"""
from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from ..pipeline.map_bag import BagFrames
from .ahead import ENCODE_WORKERS, MAX_ENCODE_AHEAD, ProcessEncoder, ThreadEncoder, frames_ahead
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
    should_stop: Callable[[], bool] = lambda: False  # e.g. SIGINT: stop, keep what was done (a partial report)
    encode_ahead: int = 0  # > 0: read, decode and encode up to this many live frames ahead (replay/ahead.py)
    encode_worker: str = "process"  # where they are encoded: a forked "process" or a "thread"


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
    detections_clipped: int = 0  # external boxes cut to the image (or dropped: nothing inside it)
    notes: List[str] = field(default_factory=list)  # worked around, nothing lost
    stopped: bool = False  # interrupted (SIGINT): the report is partial
    output_error: str = ""  # writing the output failed (disk full): what was kept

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
                "model": self.model, "out": self.out, "report": self.report, "drive_span_s": self.drive_span_s,
                "detections_clipped": self.detections_clipped, "notes": self.notes, "partial": self.stopped,
                "output_error": self.output_error}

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
        if self.detections_clipped:
            lines.append(f"external detections clipped to the image: {self.detections_clipped}")
        if self.stopped:
            lines.append("interrupted: the output and the report hold the frames before the stop (partial)")
        lines += [f"note: {n}" for n in self.notes]
        if self.problems:
            lines += [f"problem: {p}" for p in self.problems]
        return "\n".join(lines)


class OutputError(Exception):
    """Writing the output bag failed (disk full, file size limit, I/O error); the message names the bag."""


class _Out:
    """The output bag: messages of the typestore's types, serialized with it, written with
    rosbags. A write that fails
    raises OutputError; ``close`` then keeps what can be kept (an MCAP is cut after its last whole chunk
    and finished with a summary and metadata.yaml, see ``mcap_finish``)."""

    def __init__(self, path: str, storage: str) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        from ..bags.typestore import typestore
        from ..ros.convert import RosbagsTypes

        p = Path(path)
        if p.exists():
            raise ValueError(f"{p} exists already; rosbag2 output must be a new folder")
        if storage not in ("mcap", "sqlite3"):
            raise ValueError(f"storage must be mcap or sqlite3, got {storage!r}")
        self.path, self.storage = p, storage
        self.ts = typestore()
        self.types = RosbagsTypes(self.ts)
        self.writer = Writer(p, version=9,
                             storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self.writer.open()
        self.conns: Dict[str, Any] = {}
        self.count = 0
        self.failed: Optional[str] = None  # why writing stopped
        self.kept = ""  # what close() kept after a failure

    def write(self, topic: str, ns: int, msg: Any) -> None:
        import sqlite3

        if self.failed:
            raise OutputError(self.failed)
        try:
            c = self.conns.get(topic)
            if c is None:
                c = self.conns[topic] = self.writer.add_connection(topic, OUTPUT_TOPICS[topic], typestore=self.ts)
            self.writer.write(c, ns, self.types.serialize(msg))
        except (OSError, sqlite3.Error) as exc:
            self.failed = f"output bag {self.path}: writing failed ({_oserror(exc)})"
            raise OutputError(self.failed) from None
        self.count += 1

    def close(self) -> None:
        import sqlite3

        if self.writer is None:
            return
        writer, self.writer = self.writer, None
        if not self.failed:
            try:
                writer.close()
                return
            except (OSError, sqlite3.Error) as exc:
                self.failed = f"output bag {self.path}: closing failed ({_oserror(exc)})"
        try:
            writer.abort()
        except (OSError, sqlite3.Error):
            pass  # the file is closed all the same
        self.kept = self._salvage()

    def _salvage(self) -> str:
        """What is left of a failed output: an MCAP is finished in place; sqlite3 keeps nothing."""
        if self.storage != "mcap":
            return "nothing of the sqlite3 bag could be kept (rosbags commits it only when it is closed)"
        from ..bags.mcap_finish import finish_mcap, write_metadata

        mcap = self.path / f"{self.path.name}.mcap"
        try:
            info = finish_mcap(mcap)
            write_metadata(self.path, mcap, info)
        except (OSError, ValueError) as exc:
            return f"it could not be finished ({_oserror(exc)})"
        return (f"it is closed after its last whole chunk with {info.message_count} messages "
                f"(summary and metadata.yaml written)")


def _oserror(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror}" + (f": {exc.filename}" if exc.filename else "")
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def _companion_topics(values: Dict[str, Any], info: str, pose: str, dets: str) -> tuple[str, str, str]:
    """The companion topics a camera's frames are paired with ("" = not used), as the node does."""
    return info if values["use_camera_info"] else "", pose if values["use_pose"] else "", dets


def _tolerance(values: Dict[str, Any]) -> int:
    return int(round(float(values["sync_tolerance_s"]) * 1e9))


def load_values(opts: ReplayOptions) -> Dict[str, Any]:
    """The node's parameters of a replay: the parameter file's (or the defaults), then ``overrides``."""
    from ..pipeline import params as P

    return P.apply(P.load_yaml(opts.params) if opts.params else P.defaults(), opts.overrides)


@dataclass
class _Run:
    """One replay's resolved inputs (the options are never changed)."""

    opts: ReplayOptions
    values: Dict[str, Any]
    image_topic: str
    external: bool
    map_bag: str
    report_path: Path


def _resolve(opts: ReplayOptions) -> _Run:
    """Parameters, topics and paths of a replay, checked before anything is written."""
    values = load_values(opts)
    if not 0 <= int(opts.encode_ahead) <= MAX_ENCODE_AHEAD:
        raise ValueError(f"encode_ahead must be 0..{MAX_ENCODE_AHEAD} frames, got {opts.encode_ahead}")
    if opts.encode_worker not in ENCODE_WORKERS:
        raise ValueError(f"encode_worker must be one of {ENCODE_WORKERS}, got {opts.encode_worker!r}")
    if opts.encode_ahead and opts.encode_worker == "process" and str(values["device"]).split(":")[0] != "cpu":
        raise ValueError(f"--encode-worker process needs device cpu (a CUDA context does not survive the fork), "
                         f"got {values['device']!r}: use --encode-worker thread")
    for p in (opts.drive, opts.map):
        if p and not Path(p).exists():
            raise FileNotFoundError(f"{p}: no such bag")
    image_topic = opts.image_topic
    if values["input_transport"] == "compressed" and image_topic == LIVE_DEFAULTS[0]:
        image_topic = LIVE_DEFAULTS[0] + "/compressed"
    external = values["detection_source"] == "external"
    if external and not opts.detections_topic:
        raise ValueError("detection_source is external: give the live detections topic (--detections-topic)")
    report = Path(opts.report) if opts.report else Path(str(opts.out).rstrip("/") + ".report.jsonl")
    return _Run(opts, values, image_topic, external, opts.map or opts.drive, report)


def _pipeline(run: _Run, summ: ReplaySummary, log: Callable[[str], None]) -> Any:
    """The ChangePipeline of the node's parameters over the given or loaded model (never changed)."""
    from ..pipeline import ChangePipeline, load_model
    from ..pipeline import params as P

    v = run.values
    if run.opts.model is not None:  # a ready model (tests, benchmarks)
        model, summ.model = run.opts.model, "given model"
    else:
        lm = load_model(v["model_path"], v["model_config"], v["device"], warn=log)
        model, summ.model = lm.model, lm.source
    pipe = ChangePipeline(model, P.pipeline_config(v))
    pipe.set_thresholds(**P.threshold_kwargs(v))
    return pipe


def _load_keyframes(run: _Run, pipe: Any, summ: ReplaySummary, log: Callable[[str], None]) -> None:
    """The map keyframes into the pipeline, like the node's map bag (skips counted, eviction warned)."""
    from ..pipeline.map_bag import load_keyframes, read_keyframes

    v = run.values
    frames = read_keyframes(run.map_bag, v["map_image_topic"], *_companion_topics(
        v, v["map_camera_info_topic"], v["map_pose_topic"], v["map_detections_topic"] if run.external else ""),
        _tolerance(v), summ.problems, max_pixels=int(v["max_image_pixels"]), max_chunk_bytes=int(v["max_chunk_bytes"]),
        notes=summ.notes)

    def until_stopped(items: Any) -> Any:  # SIGINT while loading: stop, the report is partial
        for item in items:
            if run.opts.should_stop():
                summ.stopped = True
                return
            yield item

    try:
        got = load_keyframes(pipe, until_stopped(frames), lambda text: log(f"warning: {text}"),
                             warn_skips=False)  # counted
    except ValueError as exc:
        if run.opts.map or "no image topic" not in str(exc):
            raise
        raise ValueError(f"{exc}; keyframes: give --map MAP_BAG or set map_image_topic") from None
    summ.keyframes, summ.keyframes_skipped, summ.keyframes_evicted = got.loaded, got.skipped, got.evicted


def _frame_outputs(pipe: Any, fr: Any, debug: bool, types: Any, ahead: Any = None) -> Any:
    """(result, the node's output messages) of one frame, or the (reason, detail) of its skip; ``ahead``:
    its ``encode_ahead`` or None."""
    from ..ros.convert import result_msgs, scores_are_probabilities

    if isinstance(fr, tuple):
        return fr[0].value, fr[1]
    res = pipe.process(fr, ahead)
    if not res.ok:
        return res.reason.value, res.detail
    kf = pipe.store.get(res.keyframe.keyframe_id)
    return res, result_msgs(res, fr.image, kf.frame.image if kf is not None else None, debug=debug, types=types,
                            change_probability=scores_are_probabilities(pipe.model))


def _replay_live(run: _Run, pipe: Any, out: _Out, summ: ReplaySummary, rb: ReportBuilder, progress: bool) -> None:
    """Every live frame through the pipeline into the output bag (a result or a counted skip)."""
    o, v = run.opts, run.values
    src = BagFrames(o.drive, run.image_topic, *_companion_topics(v, o.camera_info_topic, o.pose_topic,
                    o.detections_topic if run.external else ""), tolerance_ns=_tolerance(v), problems=summ.problems,
                    required=("detections",), max_pixels=int(v["max_image_pixels"]),
                    max_chunk_bytes=int(v["max_chunk_bytes"]), notes=summ.notes)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max(0, src.count), unit="frame", file=sys.stderr, desc="replay", leave=False)
    stamps: List[int] = []
    t_loop = time.perf_counter()
    encoder = None
    if o.encode_ahead > 0:
        encoder = ProcessEncoder(pipe, v["device"]) if o.encode_worker == "process" else ThreadEncoder(pipe)
        frames = frames_ahead(src.frames(), encoder, o.encode_ahead)
    else:
        frames = ((ns, fr, img, None) for ns, fr, img in src.frames())
    try:
        for ns, fr, img, ahead in frames:
            if o.should_stop():
                summ.stopped = True
                break
            summ.frames_read += 1
            stamps.append(ns)
            _replay_frame(run, pipe, out, summ, rb, ns, fr, img, ahead)
            if bar is not None:
                bar.update(1)
    finally:
        frames.close()  # the worker stops (frames_ahead) before anything else is closed
        if encoder is not None:
            encoder.close()
        summ.loop_s = time.perf_counter() - t_loop
        if bar is not None:
            bar.close()
        summ.drive_span_s = (max(stamps) - min(stamps)) / 1e9 if stamps else 0.0


def _replay_frame(run: _Run, pipe: Any, out: _Out, summ: ReplaySummary, rb: ReportBuilder, ns: int, fr: Any,
                  img: Any, ahead: Any = None) -> None:
    """One live frame: its outputs, or a counted skip with a /diagnostics message (OutputError: writing failed)."""
    from ..ros.convert import header_msg, label_info_msg, skip_diagnostics_msg

    types = out.types
    frame_id = str(img.header.frame_id) if img is not None else ""
    if summ.frames_read == 1:  # like the node's latched label_info, once, before the first result
        out.write("/label_info", ns, label_info_msg(pipe.model.cfg.classes, header_msg(ns, frame_id, types),
                                                    pipe.settings.score_threshold, types))
    got = _frame_outputs(pipe, fr, bool(run.values["publish_debug_image"]), types, ahead)
    if isinstance(got[0], str):
        summ.skipped[got[0]] += 1
        out.write("/diagnostics", ns, skip_diagnostics_msg(ns, frame_id, got[0], got[1], types))
        return
    res, msgs = got
    for topic, msg in msgs.items():
        out.write("/" + topic, ns, msg)
    summ.processed += 1
    summ.ms_per_frame.append(float(res.timings_ms.get("total", 0.0)))
    summ.f_sources[res.f_source.name] += 1
    summ.statuses.update(c.status.name for c in res.change.changes)
    rb.add(frame_from_msg(msgs["changes"]))


def _write_report(run: _Run, summ: ReplaySummary, rb: ReportBuilder) -> None:
    o = run.opts
    gt = o.ground_truth
    if gt is None and (Path(o.drive).parent / "ground_truth.json").is_file():
        gt = str(Path(o.drive).parent / "ground_truth.json")
    header = {"frames": summ.processed, "k": o.vote_k, "n": o.vote_n,
              "drive_bag": str(Path(o.drive).resolve()), "map_bag": str(Path(run.map_bag).resolve()),
              "output_bag": str(Path(o.out).resolve()), "model": summ.model,
              "ground_truth": str(Path(gt).resolve()) if gt else "",
              "topics": {"live_image": run.image_topic, "keyframe_image": run.values["map_image_topic"],
                         "change_mask": "/change_mask", "keyframe_change_mask": "/keyframe_change_mask",
                         "changes": "/changes"}}
    if summ.stopped or summ.output_error:
        header["partial"] = True
        header["partial_why"] = "interrupted" if summ.stopped else summ.output_error
    try:
        write_report(run.report_path, rb.records(), header)
    except OSError as exc:
        summ.problems.append(f"report {run.report_path}: not written ({_oserror(exc)})")
        summ.report = ""


def replay(opts: ReplayOptions, progress: bool = True,
           log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> ReplaySummary:
    """Run the drive through the pipeline into ``opts.out``; returns the summary (the bag is always
    closed). ``opts`` is left as given.

    A failed write (disk full) stops the run: ``output_error`` says what was kept; ``opts.should_stop``
    (SIGINT) stops it with ``stopped`` set. Either way the report of what was done is written."""
    run = _resolve(opts)
    summ = ReplaySummary(out=str(opts.out), report=str(run.report_path))
    t_wall = time.perf_counter()
    out = _Out(opts.out, opts.storage)  # first: whatever happens next, a valid bag is left behind
    pipe = None
    rb = ReportBuilder(opts.vote_k, opts.vote_n)
    try:
        pipe = _pipeline(run, summ, log)
        _load_keyframes(run, pipe, summ, log)
        if not summ.stopped:
            try:
                _replay_live(run, pipe, out, summ, rb, progress)
            except OutputError as exc:
                summ.output_error = str(exc)
        summ.detections_clipped = pipe.clipped_detections
    finally:
        out.close()
        if pipe is not None:
            pipe.close()
        summ.messages_written = out.count
        summ.wall_s = time.perf_counter() - t_wall
    if out.failed:
        summ.output_error = f"{out.failed}; {out.kept}"
    _write_report(run, summ, rb)
    return summ
