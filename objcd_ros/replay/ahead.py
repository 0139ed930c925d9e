"""Live frames read, decoded and encoded ahead of the replay (``objcd replay --encode-ahead N``).

The replay's thread matches, converts and writes frame k while a worker thread reads and decodes
the next frames and has each encoded (``ChangePipeline.encode_ahead``: the live detector or the
external boxes' RoI features) by an encoder: ``ProcessEncoder``, a forked process with the
pipeline and model it inherits (the encode is much Python around torch ops: in a thread of the
same process it waits for the GIL the replay thread holds), or ``ThreadEncoder``, the worker
thread itself. ``process(frame, ahead)`` uses an encoding only when it was made with the current
settings and counts it only then, so the output bag and the report are the serial replay's.
At most ``depth`` items wait in a bounded queue (each holds a decoded image and its encoding).
"""
from __future__ import annotations

import pickle
import queue
import threading
from typing import Any, Generator, Iterator, Optional, Tuple

ENCODE_WORKERS = ("process", "thread")
MAX_ENCODE_AHEAD = 16  # frames decoded ahead at most (memory: each holds its image and encoding)


class _Done:
    """A value already there (``ThreadEncoder.submit``)."""

    def __init__(self, value: Any) -> None:
        self.value = value

    def result(self) -> Any:
        return self.value


class ThreadEncoder:
    """``pipe.encode_ahead`` on the calling (worker) thread."""

    def __init__(self, pipe: Any) -> None:
        self.pipe = pipe

    def submit(self, frame: Any) -> _Done:
        return _Done(self.pipe.encode_ahead(frame))

    def close(self) -> None:
        pass


_CHILD_PIPE: Any = None  # the pipeline a forked encoder inherits (set before the fork)


def _encode_in_child(frame: Any) -> Optional[bytes]:
    """The child's ``encode_ahead``, pickled without the frame (the parent has it); an error that does not
    pickle becomes a RuntimeError with its text."""
    enc = _CHILD_PIPE.encode_ahead(frame)
    if enc is None:
        return None
    enc.frame = None
    if enc.error is not None:
        try:
            pickle.loads(pickle.dumps(enc.error))  # some errors pickle but do not unpickle (several init args)
        except Exception:  # noqa: BLE001 - any such error: its text, in the kind process() tells apart
            kind = next((k for k in (LookupError, ValueError, RuntimeError) if isinstance(enc.error, k)), Exception)
            enc.error = kind(f"{type(enc.error).__name__}: {enc.error}")
    return pickle.dumps(enc, protocol=pickle.HIGHEST_PROTOCOL)


def _child_init() -> None:
    """The forked encoder's torch on one thread: the parent's OpenMP pool does not survive the fork (with
    more than one thread the child's first parallel op waits for it for ever)."""
    import torch

    torch.set_num_threads(1)


class ProcessEncoder:
    """``pipe.encode_ahead`` in one forked process: the pipeline, its keyframes and model as they are when it
    is made (copy on write), torch on one thread there; frames go there and encodings come back pickled
    (our own child's data, plain pickle: tensors as bytes, the same values). CPU only: a CUDA context does
    not survive a fork (``device`` other than cpu is a ValueError: use the thread encoder)."""

    def __init__(self, pipe: Any, device: str = "cpu") -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        if str(device).split(":")[0] != "cpu":
            raise ValueError(f"--encode-worker process needs device cpu (a CUDA context does not survive the "
                             f"fork), got {device!r}: use --encode-worker thread")
        global _CHILD_PIPE
        _CHILD_PIPE = pipe
        self.pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"), initializer=_child_init)
        self.pool.submit(int).result()  # fork now, from this thread, before the reader thread starts

    def submit(self, frame: Any) -> "_Pending":
        """The frame sent to the encoder process (it queues the next ones while it encodes)."""
        return _Pending(self.pool.submit(_encode_in_child, frame), frame)

    def close(self) -> None:
        global _CHILD_PIPE
        self.pool.shutdown(wait=True, cancel_futures=True)
        _CHILD_PIPE = None


class _Pending:
    """An encoding on its way back from the encoder process."""

    def __init__(self, future: Any, frame: Any) -> None:
        self.future, self.frame = future, frame

    def result(self) -> Any:
        data = self.future.result()
        if data is None:
            return None
        enc = pickle.loads(data)
        enc.frame = self.frame
        return enc


class _Raised:
    """An exception of the reader or the encoder on the worker thread, raised in the replay's thread where the
    serial replay would have met it."""

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


_END = object()


def frames_ahead(items: Iterator[Tuple[int, Any, Any]], encoder: Any, depth: int
                 ) -> Generator[Tuple[int, Any, Any, Any], None, None]:
    """``(stamp, frame or skip, image message)`` items with each frame's encoding (``encoder.submit(frame)
    .result()``; None for a skip), in order: a worker thread reads and decodes them and hands each frame to
    the encoder, at most ``depth`` items ahead of the consumer (a bounded queue: at most depth + 3 decoded
    frames in memory). An exception of the reader or the encoder is raised at its place. Closing the
    generator (or leaving it) stops the worker and waits for it."""
    q: "queue.Queue[Any]" = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for ns, fr, img in items:
                if stop.is_set() or not put((ns, fr, img, None if isinstance(fr, tuple) else encoder.submit(fr))):
                    return
            put(_END)
        except BaseException as exc:  # noqa: B902 - handed to the consumer, raised there
            put(_Raised(exc))

    worker = threading.Thread(target=work, name="objcd-replay-ahead", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, _Raised):
                raise item.exc
            ns, fr, img, pending = item
            yield ns, fr, img, None if pending is None else pending.result()
    finally:
        stop.set()
        worker.join()
