"""rclpy side of bag replay: ``play`` publishes a bag into ROS 2, ``Recorder`` writes topics to a bag.

The player publishes each message's CDR bytes unchanged (``Publisher.publish(bytes)``)
on a publisher of the message's real type, at the recorded rate (or ``rate`` times
it), optionally with /clock. Topics whose (output) name contains ``keyframe`` are
latched (reliable, transient-local, depth = their message count) because
change_node subscribes to its keyframe topics that way; everything else is
reliable + volatile, which best-effort (sensor-data) subscribers accept too.
The recorder subscribes raw with each publisher's own reliability and durability
and writes what arrives, with the receive time, into a rosbag2 bag with rosbags.
"""
from __future__ import annotations

import importlib
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

from ..bags.reader import BagReader

LATCH_DEPTH_MAX = 1000


def msg_class(msgtype: str):
    """The rclpy message class of ``pkg/msg/Name`` (ValueError when it is not installed)."""
    try:
        pkg, kind, name = msgtype.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        raise ValueError(f"message type {msgtype!r} is not installed in this ROS environment") from None


def parse_remaps(items: Iterable[str]) -> dict[str, str]:
    out = {}
    for item in items or ():
        if ":=" not in item:
            raise ValueError(f"remap must look like FROM:=TO, got {item!r}")
        a, b = item.split(":=", 1)
        out[a] = b
    return out


def _qos(latched: bool, depth: int):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, depth),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


@dataclass
class PlayStats:
    published: int = 0
    per_topic: dict = field(default_factory=dict)
    duration_s: float = 0.0
    problem: Optional[str] = None


def play(node, bag: str | Path, rate: float = 1.0, clock: bool = False, topics: Optional[list[str]] = None,
         remap: Optional[dict[str, str]] = None, latch: Iterable[str] = (), wait_s: float = 0.0,
         hold_s: float = 0.5, should_stop: Callable[[], bool] = lambda: False,
         progress: Optional[Callable[[int], None]] = None,
         spin: Optional[Callable[..., None]] = None) -> PlayStats:
    """Publish ``bag`` through ``node``; returns what was published.

    ``spin(timeout_sec=...)`` runs the node's callbacks while waiting (default
    ``rclpy.spin_once(node, ...)``; pass an executor's ``spin_once`` for other contexts).
    """
    import rclpy

    if spin is None:
        def spin(timeout_sec: float) -> None:
            rclpy.spin_once(node, timeout_sec=timeout_sec)

    if not rate > 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    remap = remap or {}
    reader = BagReader(bag, topics)
    if topics:
        missing = sorted(set(topics) - set(reader.topics))
        if missing:
            raise ValueError(f"{bag}: no topic {', '.join(missing)} (has {', '.join(sorted(reader.topics))})")
    latch = set(latch)
    pubs = {}
    for topic, info in sorted(reader.topics.items()):
        out = remap.get(topic, topic)
        latched = "keyframe" in out or out in latch or topic in latch
        depth = min(LATCH_DEPTH_MAX, info.count if info.count > 0 else LATCH_DEPTH_MAX) if latched else 10
        pubs[topic] = node.create_publisher(msg_class(info.msgtype), out, _qos(latched, depth))
    clock_pub = None
    if clock:
        from rosgraph_msgs.msg import Clock

        clock_pub = node.create_publisher(Clock, "/clock", _qos(False, 1))
    stats = PlayStats()
    if wait_s > 0:  # give subscribers time to be discovered, so the first messages are not lost
        end = time.monotonic() + wait_s
        while time.monotonic() < end and not should_stop():
            if all(p.get_subscription_count() > 0 for p in pubs.values()):
                break
            spin(timeout_sec=0.05)

    def tick(ns: int) -> None:
        if clock_pub is not None:
            m = clock_pub.msg_type()
            m.clock.sec, m.clock.nanosec = ns // 10**9, ns % 10**9
            clock_pub.publish(m)

    t_wall0 = time.monotonic()
    t_bag0 = None
    for m in reader.messages():
        if should_stop():
            break
        if t_bag0 is None:
            t_bag0 = m.timestamp
        due = t_wall0 + (m.timestamp - t_bag0) / 1e9 / rate
        while True:
            now = time.monotonic()
            if now >= due or should_stop():
                break
            if clock_pub is not None:  # /clock at about 100 Hz while waiting
                tick(t_bag0 + int((now - t_wall0) * rate * 1e9))
            spin(timeout_sec=min(0.01, due - now))
        tick(m.timestamp)
        pubs[m.topic].publish(m.raw)
        stats.published += 1
        stats.per_topic[m.topic] = stats.per_topic.get(m.topic, 0) + 1
        if progress:
            progress(stats.published)
    stats.duration_s = time.monotonic() - t_wall0
    end = time.monotonic() + hold_s  # let reliable / latched messages reach their subscribers
    while time.monotonic() < end and not should_stop():
        spin(timeout_sec=0.05)
    stats.problem = reader.problem
    reader.close()
    return stats


class Recorder:
    """Write ROS 2 topics to a rosbag2 bag (MCAP by default) as they arrive."""

    def __init__(self, node, out: str | Path, topics: list[str], storage: str = "mcap") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        from ..bags.typestore import typestore

        self.node, self.topics = node, list(topics)
        self.out = Path(out)
        if self.out.exists():
            raise ValueError(f"{self.out} exists already; rosbag2 output must be a new folder")
        if storage not in ("mcap", "sqlite3"):
            raise ValueError(f"storage must be mcap or sqlite3, got {storage!r}")
        self.ts = typestore()
        self.writer = Writer(self.out, version=9,
                             storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self.writer.open()
        self.conns: dict = {}
        self.subs: dict = {}
        self.count: dict[str, int] = {}
        self.last_rx = None
        self.idle_topics: Optional[set] = None  # topics whose messages reset the idle timer (None: all)

    def poll_topics(self) -> None:
        """Subscribe to every wanted topic that has a publisher now (with its QoS)."""
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        names = dict(self.node.get_topic_names_and_types())
        for topic in self.topics:
            if topic in self.subs or topic not in names:
                continue
            msgtype = names[topic][0]
            infos = self.node.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            rel = (ReliabilityPolicy.RELIABLE if all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                                                      for i in infos) else ReliabilityPolicy.BEST_EFFORT)
            dur = (DurabilityPolicy.TRANSIENT_LOCAL if all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                                            for i in infos) else DurabilityPolicy.VOLATILE)
            qos = QoSProfile(depth=100, reliability=rel, durability=dur)
            if msgtype not in self.ts.types:
                self.node.get_logger().warning(f"{topic}: type {msgtype} unknown to the bag typestore; skipped")
                self.subs[topic] = None
                continue
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
            self.count[topic] = 0
            self.subs[topic] = self.node.create_subscription(
                msg_class(msgtype), topic, lambda raw, t=topic: self._on(t, raw), qos, raw=True)

    def _on(self, topic: str, raw: bytes) -> None:
        self.writer.write(self.conns[topic], time.time_ns(), bytes(raw))
        self.count[topic] += 1
        if self.idle_topics is None or topic in self.idle_topics:
            self.last_rx = time.monotonic()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def record(node, out: str | Path, topics: list[str], storage: str = "mcap", duration_s: float = 0.0,
           idle_s: float = 0.0, should_stop: Callable[[], bool] = lambda: False,
           ready_file: Optional[str] = None, idle_topics: Optional[list[str]] = None,
           subscribed_file: Optional[str] = None) -> dict[str, int]:
    """Record until ``duration_s`` (0: no limit), ``idle_s`` without messages (on ``idle_topics``, default
    all) after the first one, or a stop."""
    import rclpy

    rec = Recorder(node, out, topics, storage)
    rec.idle_topics = set(idle_topics) if idle_topics else None
    t0 = time.monotonic()
    last_poll = -1.0
    try:
        if ready_file:
            Path(ready_file).write_text("recording\n")
        while not should_stop():
            now = time.monotonic()
            if now - last_poll > 0.2 and len(rec.subs) < len(rec.topics):
                rec.poll_topics()
                last_poll = now
                if subscribed_file and len(rec.subs) == len(rec.topics):
                    Path(subscribed_file).write_text("subscribed to every topic\n")
            rclpy.spin_once(node, timeout_sec=0.05)
            if duration_s and now - t0 >= duration_s:
                break
            if idle_s and rec.last_rx is not None and now - rec.last_rx >= idle_s:
                break
    finally:
        rec.close()
    return dict(rec.count)


class StopFlag:
    """SIGINT / SIGTERM set a flag instead of killing the process (so bags are closed properly)."""

    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._set)

    def _set(self, *_):
        self.stop = True

    def __call__(self) -> bool:
        return self.stop
