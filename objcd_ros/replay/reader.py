"""A rosbag2 reader (MCAP and sqlite3, via rosbags) that survives damaged bags.

``BagReader(path)`` opens a bag folder, a ``.mcap`` or a ``.db3`` file. An MCAP that
rosbags cannot open or finish (no ``metadata.yaml``, truncated so that its summary
is gone, a corrupted chunk) is read as far as it can be: it is then scanned record
by record (``scan_mcap``, which also recovers the complete messages of a cut-off
chunk) up to the damage. A sqlite3 file that sqlite refuses is a ValueError; one
that breaks while being read keeps what was read. ``problem`` holds one line
naming the file and what was lost; ``messages()`` yields everything readable, in
time order for intact bags and in file order after damage. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional


@dataclass(frozen=True)
class BagMessage:
    """One serialized message: topic, type name (``pkg/msg/Name``), bag time (ns), CDR bytes."""

    topic: str
    msgtype: str
    timestamp: int
    raw: bytes


@dataclass
class TopicInfo:
    msgtype: str
    msgdef: str  # ros2msg text with its dependencies ("" when the bag has none)
    count: int  # -1 when unknown (damaged bag)


def _storage_file(path: Path) -> Optional[Path]:
    """The single storage file inside a bag folder, or None."""
    files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    return files[0] if len(files) == 1 else None


class BagReader:
    """Read a rosbag2 bag; on damage keep the readable part and describe the rest in ``problem``."""

    def __init__(self, path: str | Path, topics: Optional[Iterable[str]] = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such bag")
        self.wanted = set(topics) if topics else None
        self.problem: Optional[str] = None
        self.topics: dict[str, TopicInfo] = {}
        self.read_count = 0
        self._reader = None
        self._fallback: Optional[Path] = None  # MCAP file scanned record by record (scan_mcap)
        self._typestore = None
        self._open()

    # ------------------------------------------------------------------ opening
    def _file(self) -> Path:
        if self.path.is_dir():
            f = _storage_file(self.path)
            return f if f else self.path
        return self.path

    def _open(self) -> None:
        from rosbags.rosbag2 import Reader

        target = self.path
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            f = _storage_file(self.path)
            if f is None:
                raise ValueError(f"{self.path}: not a rosbag2 bag (no metadata.yaml and no single .mcap/.db3 file)")
            self._note(f"{self.path / 'metadata.yaml'}: missing; reading {f.name} directly")
            target = f
        try:
            reader = Reader(target)
            reader.open()
        except Exception as exc:  # rosbags ReaderError, sqlite3 errors, yaml errors, ...
            f = self._file() if target.is_dir() else target
            if f.suffix == ".mcap":
                self._note(f"{f}: damaged bag ({_why(exc)})")
                self._fallback = f
                self._scan_schemas()
                return
            raise ValueError(f"{f}: unreadable bag ({_why(exc)})") from None
        self._reader = reader
        for c in reader.connections:
            if self.wanted is None or c.topic in self.wanted:
                info = self.topics.setdefault(c.topic, TopicInfo(c.msgtype, c.msgdef.data, 0))
                info.count += c.msgcount

    def _scan_schemas(self) -> None:
        """Topics of a damaged MCAP from its channel records (stops at the damage)."""
        for kind, rec in self._stream():
            if kind == "channel":
                topic, msgtype, msgdef = rec[1:]
                if self.wanted is None or topic in self.wanted:
                    self.topics.setdefault(topic, TopicInfo(msgtype, msgdef, -1))

    def _note(self, line: str) -> None:
        self.problem = line if self.problem is None else f"{self.problem}; {line}"

    # ------------------------------------------------------------------ reading
    def messages(self) -> Iterator[BagMessage]:
        """Every readable message of the wanted topics; damage ends the stream and sets ``problem``."""
        if self._fallback is not None:
            yield from self._fallback_messages()
            return
        assert self._reader is not None
        conns = [c for c in self._reader.connections if c.topic in self.topics]
        if not conns:
            return
        last_ts, topics_at_last = -1, set()
        gen = self._reader.messages(connections=conns)
        while True:
            try:
                conn, ts, raw = next(gen)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001 - any damage: say so, keep what was read
                f = self._file()
                if f.suffix != ".mcap":
                    self._note(f"{f}: damaged bag after {self.read_count} messages ({_why(exc)}), the rest is lost")
                    return
                # MCAP: continue past what rosbags delivered with the record-by-record reader
                self._note(f"{f}: damaged bag after {self.read_count} messages ({_why(exc)})")
                for m in self._fallback_messages(f, count=False):
                    if m.timestamp > last_ts or (m.timestamp == last_ts and m.topic not in topics_at_last):
                        self.read_count += 1
                        yield m
                return
            if ts != last_ts:
                last_ts, topics_at_last = ts, set()
            topics_at_last.add(conn.topic)
            self.read_count += 1
            yield BagMessage(conn.topic, conn.msgtype, ts, bytes(raw))

    def _fallback_messages(self, f: Optional[Path] = None, count: bool = True) -> Iterator[BagMessage]:
        for kind, rec in self._stream(messages=True, path=f):
            if kind == "message" and rec.topic in self.topics:
                self.read_count += count
                yield rec

    def _stream(self, messages: bool = False, path: Optional[Path] = None) -> Iterator[tuple[str, Any]]:
        """(kind, record) pairs of an MCAP read sequentially; damage ends it with a note."""
        f = path or self._fallback or self._file()
        n = 0
        try:
            for kind, rec in scan_mcap(f):
                if kind == "message":
                    if messages:
                        n += 1
                        yield kind, rec
                else:
                    yield kind, rec
        except _Damage as exc:
            if messages:
                self._note(f"read {n} messages before the damage ({exc}), the rest is lost")
            return
        if messages and self._fallback is not None:
            self._note(f"read all {n} messages (only the index was missing)")

    # ------------------------------------------------------------------ decoding
    @property
    def typestore(self):
        """rosbags typestore: Jazzy + our messages + whatever types the bag defines."""
        if self._typestore is None:
            from rosbags.typesys import get_types_from_msg

            from ..data.bag import typestore

            ts = typestore()
            add: dict = {}
            for info in self.topics.values():
                if info.msgtype not in ts.types and info.msgdef:
                    try:
                        add.update(get_types_from_msg(info.msgdef, info.msgtype))
                    except Exception:  # noqa: BLE001 - an undecodable definition: leave the type unknown
                        pass
            if add:
                ts.register(add)
            self._typestore = ts
        return self._typestore

    def deserialize(self, msg: BagMessage) -> Any:
        """The rosbags message object of ``msg`` (ValueError when its CDR bytes do not decode)."""
        try:
            return self.typestore.deserialize_cdr(msg.raw, msg.msgtype)
        except Exception as exc:
            raise ValueError(f"{msg.topic} at {msg.timestamp}: cannot decode {msg.msgtype} ({_why(exc)})") from None

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # noqa: BLE001
                pass
            self._reader = None

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _why(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


# ---------------------------------------------------------------------------- MCAP record scanner
MCAP_MAGIC = b"\x89MCAP0\r\n"


class _Damage(Exception):
    """Where and why a sequential MCAP scan had to stop."""


class _Buf:
    """Little-endian reads from bytes; running out raises _Damage."""

    def __init__(self, data: bytes | memoryview, what: str) -> None:
        self.d, self.i, self.what = memoryview(data), 0, what

    def take(self, n: int) -> memoryview:
        if self.i + n > len(self.d):
            raise _Damage(f"{self.what} cut off")
        out = self.d[self.i:self.i + n]
        self.i += n
        return out

    def u(self, n: int) -> int:
        return int.from_bytes(self.take(n), "little")

    def s(self) -> str:
        return bytes(self.take(self.u(4))).decode("utf-8", "replace")

    def left(self) -> int:
        return len(self.d) - self.i


def _records(buf: _Buf, schemas: dict, channels: dict, partial_ok: bool) -> Iterator[tuple[str, Any]]:
    """Schema / channel / message records of ``buf`` (a file body or a chunk); a chunk cut off ends quietly."""
    while buf.left() > 0:
        start = buf.i
        try:
            op = buf.u(1)
            length = buf.u(8)
        except _Damage:
            if partial_ok:
                return
            raise
        cut = length > buf.left()
        if cut and (partial_ok or op != 0x06):
            if partial_ok:
                return
            raise _Damage(f"record 0x{op:02x} at byte {start} cut off")
        body = _Buf(buf.take(min(length, buf.left())), f"record 0x{op:02x} at byte {start}")
        if op == 0x03:  # schema
            sid = body.u(2)
            name, _enc = body.s(), body.s()
            schemas[sid] = (name, bytes(body.take(body.u(4))).decode("utf-8", "replace"))
        elif op == 0x04:  # channel
            cid, sid = body.u(2), body.u(2)
            topic, _enc = body.s(), body.s()
            name, text = schemas.get(sid, ("", ""))
            channels[cid] = (topic, name)
            yield "channel", (cid, topic, name, text)
        elif op == 0x05:  # message
            cid, _seq, log_time, _pub = body.u(2), body.u(4), body.u(8), body.u(8)
            if cid in channels:
                topic, name = channels[cid]
                yield "message", BagMessage(topic, name, log_time, bytes(body.take(body.left())))
        elif op == 0x06:  # chunk
            body.take(16)
            size, _crc = body.u(8), body.u(4)
            comp = body.s()
            clen = body.u(8)
            avail = min(clen, body.left())
            data = body.take(avail)
            if comp:
                if avail < clen:
                    raise _Damage(f"compressed chunk at byte {start} cut off")
                data = _decompress(comp, bytes(data), size, start)
            yield from _records(_Buf(data, f"chunk at byte {start}"), schemas, channels, partial_ok=True)
            if avail < clen:
                raise _Damage(f"chunk at byte {start} cut off after {avail} of {clen} bytes")
        elif op in (0x0F, 0x02):  # data end / footer: the data section is complete
            return
        # everything else (indexes, statistics, attachments, metadata) is not needed


def _decompress(comp: str, data: bytes, size: int, where: int) -> bytes:
    try:
        if comp == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if comp == "lz4":
            import lz4.frame

            return lz4.frame.decompress(data)
    except Exception as exc:  # noqa: BLE001
        raise _Damage(f"chunk at byte {where} does not decompress ({type(exc).__name__})") from None
    raise _Damage(f"chunk at byte {where} uses unsupported compression {comp!r}")


def scan_mcap(path: Path) -> Iterator[tuple[str, Any]]:
    """("channel", (id, topic, type, msgdef)) and ("message", BagMessage) records of an MCAP file in file
    order, recovering the readable part of a cut-off chunk; raises _Damage where reading had to stop."""
    import mmap

    with open(path, "rb") as fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise _Damage("no MCAP magic at the start")
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)  # not read into memory; freed with its views
    yield from _records(_Buf(memoryview(mm)[len(MCAP_MAGIC):], "file"), {}, {}, partial_ok=False)
