"""Rolling rates, latency percentiles and skip counters for /diagnostics (no rclpy)."""
from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Deque, Dict, Optional


class RateMeter:
    """Events per second over the last ``window`` seconds."""

    def __init__(self, window: float = 5.0) -> None:
        self.window = window
        self._t: Deque[float] = deque()
        self.total = 0

    def tick(self, now: Optional[float] = None) -> None:
        self._t.append(time.monotonic() if now is None else now)
        self.total += 1

    def rate(self, now: Optional[float] = None) -> float:
        now = time.monotonic() if now is None else now
        while self._t and now - self._t[0] > self.window:
            self._t.popleft()
        return len(self._t) / self.window


class NodeStats:
    """What the node reports: input / output rates, latency p50/p95, skips by reason."""

    def __init__(self, latency_window: int = 200) -> None:
        self.lock = threading.Lock()
        self.inputs = RateMeter()
        self.outputs = RateMeter()
        self.latencies_ms: Deque[float] = deque(maxlen=latency_window)
        # where the latency goes: waiting for companions, in the queue, processing + publishing
        self.parts_ms: Dict[str, Deque[float]] = {k: deque(maxlen=latency_window) for k in ("sync", "queue", "work")}
        self.skipped: Counter = Counter()
        self.missing_companions: Counter = Counter()
        self.last_f_source = "NONE"
        self.last_inliers = 0
        self.last_skip = ""

    def latency_percentiles(self, part: Optional[str] = None) -> Dict[str, float]:
        with self.lock:
            xs = sorted(self.latencies_ms if part is None else self.parts_ms[part])
        if not xs:
            return {"p50": 0.0, "p95": 0.0}
        pick = lambda q: xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]  # noqa: E731
        return {"p50": pick(0.5), "p95": pick(0.95)}
