"""A rosbag2 reader (MCAP and sqlite3, via rosbags) that survives damaged bags.

``BagReader(path)`` opens a bag folder, a ``.mcap`` or a ``.db3`` file. An MCAP that
rosbags cannot open or finish (no ``metadata.yaml``, truncated so that its summary
is gone, a corrupted chunk) is read as far as it can be: it is then scanned record
by record (``scan_mcap``, which also recovers the complete messages of a cut-off
chunk) up to the damage. A sqlite3 file that sqlite refuses is a ValueError; one
that breaks while being read keeps what was read. ``problem`` holds one line
naming the file and what was lost; ``messages()`` yields everything readable, in
time order for intact bags and in file order after damage. No rclpy.

MCAP chunks are checked: a chunk whose stored ``uncompressed_crc`` (0 = not
computed: not checkable; rosbags writes 0, ros2 bag / the mcap writers compute it)
differs from the CRC32 of its uncompressed records, that does not decompress or
whose size is not its header's is a *bad chunk*: none of its messages is passed on
(their bytes cannot be trusted), the scan goes on with the next record, and
``problem`` names the chunk (byte offset, log-time range, messages lost by topic,
from the message index records that follow the chunk). ``bad_chunks`` lists them,
``lost_count`` counts the lost messages of the wanted topics, and
``messages(lost=True)`` also yields a ``LostMessage`` (topic, type, log time, why;
never bytes) for each, so callers can account for every message. rosbags checks
the CRC of each chunk it reads itself (on the first bad one it stops, and the rest
is read by ``scan_mcap``, which skips the chunks rosbags had delivered entirely);
no chunk is decompressed or checked twice except the ones around the failure.
"""
from __future__ import annotations

import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional, Union


@dataclass(frozen=True)
class BagMessage:
    """One serialized message: topic, type name (``pkg/msg/Name``), bag time (ns), CDR bytes."""

    topic: str
    msgtype: str
    timestamp: int
    raw: bytes


@dataclass(frozen=True)
class LostMessage:
    """A message of a bad chunk: where it was, never its bytes (``why`` names the chunk and the file)."""

    topic: str
    msgtype: str
    timestamp: int
    why: str


@dataclass(frozen=True)
class BadChunk:
    """An MCAP chunk whose messages are not used: it fails its CRC check or does not decompress."""

    offset: int  # byte offset of the chunk record in the file
    start: int  # message log-time range (ns) of its header
    end: int
    why: str  # e.g. "fails its CRC check (stored 0x..., computed 0x...)"
    # (topic, type, log time) of each of its messages, from the message index records after the
    # chunk ("" type and "channel N" for a channel whose record is lost too); None without an index
    messages: Optional[tuple[tuple[str, str, int], ...]]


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
        self.bad_chunks: list[BadChunk] = []  # MCAP chunks whose messages were not passed on
        self.lost_count = 0  # messages of the wanted topics in them (as far as their message index tells)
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
        """Topics of a damaged MCAP from its channel records (stops at the damage; bad chunks are left to
        ``messages``, which reports them)."""
        for kind, rec in self._stream():
            if kind == "channel":
                topic, msgtype, msgdef = rec[1:]
                if self.wanted is None or topic in self.wanted:
                    self.topics.setdefault(topic, TopicInfo(msgtype, msgdef, -1))

    def _note(self, line: str) -> None:
        self.problem = line if self.problem is None else f"{self.problem}; {line}"

    # ------------------------------------------------------------------ reading
    def messages(self, lost: bool = False) -> Iterator[Union[BagMessage, LostMessage]]:
        """Every readable message of the wanted topics; damage ends the stream and sets ``problem``.

        A bad MCAP chunk is skipped (see the module docstring); with ``lost`` a LostMessage stands for
        each of its messages of the wanted topics, where the chunk is met (file order)."""
        if self._fallback is not None:
            yield from self._fallback_messages(lost=lost)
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
                # MCAP: continue past what rosbags delivered with the record-by-record reader (which
                # skips the chunks rosbags delivered entirely and checks the others, bad ones included)
                self._note(f"{f}: damaged bag after {self.read_count} messages ({_why(exc)})")
                for m in self._fallback_messages(f, count=False, lost=lost, resume_after=last_ts):
                    if isinstance(m, LostMessage):
                        yield m
                    elif m.timestamp > last_ts or (m.timestamp == last_ts and m.topic not in topics_at_last):
                        self.read_count += 1
                        yield m
                return
            if ts != last_ts:
                last_ts, topics_at_last = ts, set()
            topics_at_last.add(conn.topic)
            self.read_count += 1
            yield BagMessage(conn.topic, conn.msgtype, ts, bytes(raw))

    def _fallback_messages(self, f: Optional[Path] = None, count: bool = True, lost: bool = False,
                           resume_after: Optional[int] = None) -> Iterator[Union[BagMessage, LostMessage]]:
        f = f or self._fallback
        for kind, rec in self._stream(messages=True, path=f, resume_after=resume_after):
            if kind == "message":
                if rec.topic in self.topics:
                    self.read_count += count
                    yield rec
            elif kind == "bad_chunk":
                gone = self._bad_chunk(f, rec)
                if lost:
                    yield from gone

    def _bad_chunk(self, f: Path, chunk: BadChunk) -> list[LostMessage]:
        """Record a bad chunk (``bad_chunks``, ``lost_count``, one note); its lost wanted messages."""
        self.bad_chunks.append(chunk)
        where = f"{f}: chunk at byte {chunk.offset} (log time {_secs(chunk.start)}..{_secs(chunk.end)} s)"
        if chunk.messages is None:
            self._note(f"{where} {chunk.why}: skipped, its number of messages is unknown (no message index)")
            return []
        gone = [LostMessage(t, name, ts, f"{where} {chunk.why}") for t, name, ts in chunk.messages if t in self.topics]
        self.lost_count += len(gone)
        by_topic = ", ".join(f"{t} {n}" for t, n in sorted(Counter(m.topic for m in gone).items()))
        other = len(chunk.messages) - len(gone)
        self._note(f"{where} {chunk.why}: its {len(gone)} messages" + (f" ({by_topic})" if by_topic else "")
                   + (f" and {other} of other topics" if other else "") + " are skipped")
        return gone

    def _stream(self, messages: bool = False, path: Optional[Path] = None,
                resume_after: Optional[int] = None) -> Iterator[tuple[str, Any]]:
        """(kind, record) pairs of an MCAP read sequentially; damage ends it with a note."""
        f = path or self._fallback or self._file()
        n = bad = orphans = 0
        try:
            for kind, rec in scan_mcap(f, resume_after=resume_after):
                if kind == "message":
                    if messages:
                        n += 1
                        yield kind, rec
                elif kind == "bad_chunk":
                    if messages:
                        bad += 1
                        yield kind, rec
                elif kind == "orphan":
                    orphans += messages
                else:
                    yield kind, rec
        except _Damage as exc:
            if messages:
                self._orphans(orphans)
                self._note(f"read {n} messages before the damage ({exc}), the rest is lost")
            return
        self._orphans(orphans)
        if messages and self._fallback is not None:
            self._note(f"read all {n} messages (only the index was missing)" if not bad else
                       f"read the {n} messages of the intact chunks (the index was missing too)")

    def _orphans(self, n: int) -> None:
        if n:
            self._note(f"{n} messages of channels without a readable channel record (in a bad chunk?) are "
                       f"skipped: their topic is unknown")

    # ------------------------------------------------------------------ decoding
    @property
    def typestore(self):
        """rosbags typestore: Jazzy + our messages + whatever types the bag defines."""
        if self._typestore is None:
            from rosbags.typesys import get_types_from_msg

            from .typestore import typestore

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


def _secs(ns: int) -> str:
    """A bag time in seconds with all its nanoseconds."""
    return f"{ns // 10**9}.{ns % 10**9:09d}"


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


def _records(buf: _Buf, schemas: dict, channels: dict, partial_ok: bool,
             skip_before: Optional[int] = None) -> Iterator[tuple[str, Any]]:
    """Channel / message / bad_chunk / orphan records of ``buf`` (a file body or a chunk); a chunk cut off
    ends quietly. A chunk is checked (size, CRC when stored) before any of its records is used; one that
    fails is a BadChunk and the scan goes on after it. Chunks that end before ``skip_before`` are skipped."""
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
            else:
                yield "orphan", log_time
        elif op == 0x06:  # chunk
            t0, t1, size, crc = body.u(8), body.u(8), body.u(8), body.u(4)
            comp = body.s()
            clen = body.u(8)
            if skip_before is not None and t1 < skip_before:
                continue  # all its messages were delivered already: not decompressed again
            avail = min(clen, body.left())
            data = body.take(avail)
            if avail < clen and not cut:  # a whole record that cannot hold the data its header claims
                yield "bad_chunk", BadChunk(start, t0, t1, f"claims {clen} bytes of data, its record holds {avail}",
                                            _index_after(buf, channels))
                continue
            if avail < clen:  # cut off: the complete records of an uncompressed chunk (cannot be checked)
                if comp:
                    raise _Damage(f"compressed chunk at byte {start} cut off")
                yield from _records(_Buf(data, f"chunk at byte {start}"), schemas, channels, partial_ok=True)
                raise _Damage(f"chunk at byte {start} cut off after {avail} of {clen} bytes")
            why = None
            if comp:
                try:
                    data = _decompress(comp, bytes(data), size)
                except _Damage as exc:
                    why = str(exc)
            if why is None and len(data) != size:
                why = f"holds {len(data)} bytes where its header says {size}"
            if why is None and crc:
                got = zlib.crc32(data)
                if got != crc:
                    why = f"fails its CRC check (stored 0x{crc:08x}, computed 0x{got:08x})"
            if why is not None:
                yield "bad_chunk", BadChunk(start, t0, t1, why, _index_after(buf, channels))
                continue
            yield from _records(_Buf(data, f"chunk at byte {start}"), schemas, channels, partial_ok=True)
        elif op in (0x0F, 0x02):  # data end / footer: the data section is complete
            return
        # everything else (indexes, statistics, attachments, metadata) is not needed


def _index_after(buf: _Buf, channels: dict) -> Optional[tuple[tuple[str, str, int], ...]]:
    """(topic, type, log time) of a chunk's messages from the message index records that follow it (read
    ahead, ``buf`` is not moved); None when there are none."""
    peek = _Buf(buf.d[buf.i:], "message index")
    out: list[tuple[str, str, int]] = []
    found = False
    try:
        while peek.left() > 0 and peek.d[peek.i] == 0x07:
            peek.u(1)
            rec = _Buf(peek.take(peek.u(8)), "message index")
            cid = rec.u(2)
            entries = rec.take(rec.u(4))
            found = True
            topic, name = channels.get(cid, (f"channel {cid}", ""))
            out += [(topic, name, int.from_bytes(entries[j:j + 8], "little")) for j in range(0, len(entries) - 15, 16)]
    except _Damage:
        pass  # a cut-off index: what it gave
    return tuple(sorted(out, key=lambda x: x[2])) if found else None


def _decompress(comp: str, data: bytes, size: int) -> bytes:
    try:
        if comp == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if comp == "lz4":
            import lz4.frame

            return lz4.frame.decompress(data)
    except Exception as exc:  # noqa: BLE001
        raise _Damage(f"does not decompress ({_why(exc)})") from None
    raise _Damage(f"uses unsupported compression {comp!r}")


def _summary_channels(view: memoryview, schemas: dict, channels: dict) -> list[tuple]:
    """Channel records of the summary section, also put in ``schemas`` / ``channels`` (none when the
    footer or the summary cannot be read)."""
    n, foot_at = len(view), len(view) - len(MCAP_MAGIC) - 29
    if foot_at < len(MCAP_MAGIC) or bytes(view[n - len(MCAP_MAGIC):]) != MCAP_MAGIC:
        return []
    foot = _Buf(view[foot_at:n - len(MCAP_MAGIC)], "footer")
    if foot.u(1) != 0x02 or foot.u(8) != 20:
        return []
    start, offsets = foot.u(8), foot.u(8)
    end = offsets or foot_at
    if not len(MCAP_MAGIC) <= start < end <= foot_at:
        return []
    s: dict = {}
    c: dict = {}
    try:
        found = [rec for kind, rec in _records(_Buf(view[start:end], "summary"), s, c, partial_ok=False)
                 if kind == "channel"]
    except _Damage:
        return []
    schemas.update(s)
    channels.update(c)
    return found


def scan_mcap(path: Path, resume_after: Optional[int] = None) -> Iterator[tuple[str, Any]]:
    """Records of an MCAP file in file order: ("channel", (id, topic, type, msgdef)), ("message",
    BagMessage), ("bad_chunk", BadChunk) for a chunk that fails its check (its messages are not yielded)
    and ("orphan", log time) for a message of a channel without a channel record; the complete messages
    of a cut-off chunk are recovered; raises _Damage where reading had to stop. The channels of a
    readable summary come first; with them, ``resume_after`` (ns) skips, without decompressing, the
    chunks whose messages are all older (BagReader resuming after rosbags)."""
    import mmap

    with open(path, "rb") as fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise _Damage("no MCAP magic at the start")
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)  # not read into memory; freed with its views
    view = memoryview(mm)
    schemas: dict = {}
    channels: dict = {}
    for rec in _summary_channels(view, schemas, channels):
        yield "channel", rec
    body = _Buf(view, "file")
    body.i = len(MCAP_MAGIC)  # offsets in messages are file offsets
    yield from _records(body, schemas, channels, partial_ok=False,
                        skip_before=resume_after if channels else None)
