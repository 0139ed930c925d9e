"""Drives read on Ray: one actor per worker (the model loaded once per actor), results handed to the
writer in list order. The only module of objcd_ros that imports Ray.

With no address, ``ray.init(num_cpus=N)`` starts a local Ray on this machine; ``--address`` or
``RAY_ADDRESS`` connects to a cluster (its nodes need objcd_ros and the bags at the same paths).
An actor killed mid-drive is restarted and its task retried (``max_restarts`` /
``max_task_retries``); the worker writes nothing, so a retried drive is still applied once.
"""
from __future__ import annotations

import os
from collections import deque
from typing import Any, Dict, Iterator, List, Optional, Tuple

try:
    import ray
except ImportError:  # optional: objcd fleet then runs serially in-process
    ray = None

from .work import DriveWorker

OBJECT_STORE_BYTES = 512 * 2**20  # readings are ~0.1-1 MiB per frame; keep the local store small


def available() -> bool:
    return ray is not None


def start(workers: int, address: Optional[str]) -> str:
    """Connect to (or start) Ray; a one-line description of where."""
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address, log_to_driver=False)
        return f"Ray cluster at {address}"
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
             object_store_memory=OBJECT_STORE_BYTES)
    return f"local Ray, {workers} CPUs"


def stop() -> None:
    if ray is not None and ray.is_initialized():
        ray.shutdown()


def actors(workers: int, values: Dict[str, Any], survey_bag: str, detections_topic: str, store: str = ""
           ) -> List[Any]:
    """N actors, one CPU each; restarted (and their task retried) when their process dies. Each reads
    the survey keyframes' encodings from the map store ``store`` (a path or URL) at start-up."""
    Remote = ray.remote(num_cpus=1, max_restarts=2, max_task_retries=2)(DriveWorker)
    return [Remote.remote(values, survey_bag, detections_topic, 1, store=store) for _ in range(workers)]


def change_net(actor: Any) -> Any:
    return ray.get(actor.change_net.remote())


def survey_note(actor: Any) -> str:
    return ray.get(actor.survey_note.remote())


def readings(pool: List[Any], todo: List[Tuple[str, str]]) -> Iterator[Tuple[int, Any]]:
    """(index into todo, DriveReading or the exception) in todo order; every actor kept busy with one
    drive at a time, the next drive to whichever finishes first."""
    pending = deque(enumerate(todo))
    running: Dict[Any, Tuple[int, Any]] = {}
    done: Dict[int, Any] = {}

    def submit(actor: Any) -> None:
        i, (bag, fp) = pending.popleft()
        running[actor.observe.remote(bag, fp)] = (i, actor)

    for a in pool:
        if pending:
            submit(a)
    for want in range(len(todo)):
        while want not in done:
            ready, _ = ray.wait(list(running), num_returns=1)
            i, actor = running.pop(ready[0])
            try:
                done[i] = ray.get(ready[0])
            except Exception as exc:  # the drive's own error (a corrupt bag), or retries used up
                done[i] = exc
            if pending:
                submit(actor)
        yield want, done.pop(want)
