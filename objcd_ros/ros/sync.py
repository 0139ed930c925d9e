"""Pairing messages by header stamp, and the latest-frame-wins queue (no rclpy).

``StampSynchronizer``: one master stream (the image) and named companion streams
(camera_info, pose, detections). A master is emitted as soon as every stream it
waits for has a message with the same stamp (``tolerance_ns`` 0) or the nearest
one within ``tolerance_ns`` (``pipeline.stamps``: the rule replay uses too). A companion stream is waited for when it is
``required``, or ``wait_if_unseen``, or has delivered at least one message
(so an unused optional pose topic does not hold images back), or is a ``grace``
stream not seen yet while the first master is younger than ``grace_ns`` (the
first frames of a drive wait for their first pose / camera_info instead of racing
them). A master still waiting after ``timeout_ns`` (receive time) is emitted with
what it has and the names of the missing streams; streams never seen are named in
``unseen``; the caller decides (missing required -> unpaired).
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Deque, Dict, List, Optional, Tuple

from ..pipeline.stamps import StampIndex


@dataclass
class Stream:
    required: bool = False
    wait_if_unseen: bool = False
    grace: bool = False  # waited while unseen during the synchroniser's grace_ns after the first master
    seen: bool = False
    buffer: Deque[Tuple[int, Any]] = field(default_factory=lambda: deque(maxlen=100))


@dataclass
class Emission:
    stamp_ns: int
    master: Any
    companions: Dict[str, Any]  # name -> message (absent when missing)
    missing: List[str]  # streams waited for that had no message in time
    missing_required: List[str]
    received_ns: int  # when the master arrived
    emitted_ns: int = 0  # when it left the synchroniser
    unseen: List[str] = field(default_factory=list)  # streams that never delivered a message (not waited for)

    @property
    def complete(self) -> bool:
        return not self.missing_required


class StampSynchronizer:
    def __init__(self, streams: Dict[str, Stream], tolerance_ns: int = 0, timeout_ns: int = 500_000_000,
                 max_pending: int = 20, grace_ns: int = 0) -> None:
        self.streams = streams
        self.grace_ns = int(grace_ns)
        self._first_master_ns: Optional[int] = None
        self.tolerance_ns = int(tolerance_ns)
        self.timeout_ns = int(timeout_ns)
        self.max_pending = int(max_pending)
        self._pending: Deque[Tuple[int, Any, int]] = deque()  # (stamp, master, received)
        self._lock = threading.Lock()
        self.overflow = 0  # masters pushed out of the pending list (emitted as missing)

    def _waited(self, now: int) -> List[str]:
        in_grace = self._first_master_ns is not None and now - self._first_master_ns < self.grace_ns
        return [n for n, s in self.streams.items()
                if s.required or s.wait_if_unseen or s.seen or (s.grace and in_grace)]

    def _find(self, name: str, stamp: int) -> Optional[Any]:
        return StampIndex(self.streams[name].buffer, self.tolerance_ns).find(stamp)

    def _try(self, stamp: int, master: Any, received: int, now: int, force: bool) -> Optional[Emission]:
        found, missing = {}, []
        for name in self._waited(now):
            m = self._find(name, stamp)
            if m is None:
                missing.append(name)
            else:
                found[name] = m
        for name in self.streams:  # streams not waited for still contribute when they match
            if name not in found and name not in missing:
                m = self._find(name, stamp)
                if m is not None:
                    found[name] = m
        if missing and not force and now - received < self.timeout_ns:
            return None
        req = [n for n in missing if self.streams[n].required]
        unseen = [n for n, s in self.streams.items() if not s.seen and n not in missing]
        return Emission(stamp, master, found, missing, req, received, now, unseen)

    def _drain(self, now: int) -> List[Emission]:
        out, keep = [], deque()
        while self._pending:
            stamp, master, received = self._pending.popleft()
            e = self._try(stamp, master, received, now, force=False)
            if e is None:
                keep.append((stamp, master, received))
            else:
                out.append(e)
        while len(keep) > self.max_pending:
            stamp, master, received = keep.popleft()
            self.overflow += 1
            out.append(self._try(stamp, master, received, now, force=True))
        self._pending = keep
        return out

    def add_master(self, stamp_ns: int, msg: Any, now_ns: int) -> List[Emission]:
        with self._lock:
            if self._first_master_ns is None:
                self._first_master_ns = int(now_ns)
            self._pending.append((int(stamp_ns), msg, int(now_ns)))
            return self._drain(now_ns)

    def add(self, name: str, stamp_ns: int, msg: Any, now_ns: int) -> List[Emission]:
        with self._lock:
            s = self.streams[name]
            s.seen = True
            s.buffer.append((int(stamp_ns), msg))
            return self._drain(now_ns)

    def poll(self, now_ns: int) -> List[Emission]:
        """Emit the masters whose wait timed out."""
        with self._lock:
            return self._drain(now_ns)

    def pending(self) -> int:
        return len(self._pending)

    def discard(self) -> int:
        """Drop the masters still waiting for companions; returns how many there were."""
        with self._lock:
            n = len(self._pending)
            self._pending.clear()
            return n


class LatestQueue:
    """Bounded queue where a put beyond ``maxsize`` drops the oldest item (latest wins).

    ``put`` returns the dropped items so the caller can count and report them.
    ``put_priority`` items (keyframes) wait in their own queue, bounded by
    ``priority_max`` (oldest dropped and returned, like ``put``). The worker is shared
    fairly: while both queues hold items, ``get`` alternates between them, so a flood
    of keyframes cannot stop live output (and live frames cannot starve keyframes)."""

    def __init__(self, maxsize: int = 1, priority_max: int = 1000) -> None:
        self.maxsize = max(1, int(maxsize))
        self.priority_max = max(1, int(priority_max))
        self._items: Deque[Any] = deque()
        self._priority: Deque[Any] = deque()
        self._cv = threading.Condition()
        self.dropped = 0
        self.priority_dropped = 0
        self._last_was_priority = False
        self._closed = False

    def put(self, item: Any) -> List[Any]:
        with self._cv:
            self._items.append(item)
            dropped = []
            while len(self._items) > self.maxsize:
                dropped.append(self._items.popleft())
            self.dropped += len(dropped)
            self._cv.notify()
            return dropped

    def put_priority(self, item: Any) -> List[Any]:
        """Queue a keyframe; returns the oldest ones pushed out beyond ``priority_max``."""
        with self._cv:
            self._priority.append(item)
            dropped = []
            while len(self._priority) > self.priority_max:
                dropped.append(self._priority.popleft())
            self.priority_dropped += len(dropped)
            self._cv.notify()
            return dropped

    def get(self, timeout: Optional[float] = None) -> Optional[Any]:
        """The next item (alternating between the two queues while both hold some);
        None after ``timeout`` s / when closed."""
        with self._cv:
            if not self._items and not self._priority and not self._closed:
                self._cv.wait(timeout)
            take_priority = bool(self._priority) and (not self._items or not self._last_was_priority)
            if take_priority:
                self._last_was_priority = True
                return self._priority.popleft()
            self._last_was_priority = False
            return self._items.popleft() if self._items else None

    def clear(self) -> List[Any]:
        """Remove and return the droppable items (priority items stay)."""
        with self._cv:
            items = list(self._items)
            self._items.clear()
            return items

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        return len(self._items)

    def priority_len(self) -> int:
        return len(self._priority)
