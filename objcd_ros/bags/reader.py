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


DEFAULT_MAX_CHUNK_BYTES = 64 << 20
"""Largest MCAP chunk (uncompressed or compressed) or message record read: 64 MiB (``max_chunk_bytes``).

A chunk declaring more is not decompressed: it is a bad chunk (skipped and reported like a CRC
failure). A 4K bgra8 raw image is 33 MB, so real chunks stay well below it."""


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
    """Read a rosbag2 bag; on damage keep the readable part and describe the rest in ``problem``.

    ``max_chunk_bytes`` caps MCAP chunks and messages (``DEFAULT_MAX_CHUNK_BYTES``): a larger one is a
    bad chunk, never decompressed. MCAP files rosbags must not read (``mcap_gate``: a chunk above the
    cap, a compressed frame declaring another size, channels missing from the summary) are read by the
    record scanner; when rosbags delivers fewer messages than the bag declares (metadata.yaml or the
    summary), the rest is read by the scanner and any shortfall left is named in ``problem``."""

    def __init__(self, path: str | Path, topics: Optional[Iterable[str]] = None,
                 max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such bag")
        self.wanted = set(topics) if topics else None
        self.max_chunk_bytes = int(max_chunk_bytes)
        self.problem: Optional[str] = None
        self.notes: list[str] = []  # what was worked around with nothing lost (not a problem)
        self.topics: dict[str, TopicInfo] = {}
        self.read_count = 0
        self.bad_chunks: list[BadChunk] = []  # MCAP chunks whose messages were not passed on
        self.lost_count = 0  # messages of the wanted topics in them (as far as their message index tells)
        self._reader = None
        self._fallback: list[Path] = []  # MCAP files scanned record by record (scan_mcap)
        self._seen_bad: set = set()  # (file, offset) of the bad chunks recorded
        self._per_topic: Counter = Counter()  # messages read by topic
        self._damaged_open = False  # rosbags could not open the bag (vs. the gate chose the scanner)
        self._typestore = None
        self._open()

    # ------------------------------------------------------------------ opening
    def _file(self) -> Path:
        if self.path.is_dir():
            f = _storage_file(self.path)
            return f if f else self.path
        return self.path

    def _mcap_files(self) -> list[Path]:
        if self.path.is_dir():
            return sorted(p for p in self.path.iterdir() if p.suffix == ".mcap")
        return [self.path] if self.path.suffix == ".mcap" else []

    def _open(self) -> None:
        from rosbags.rosbag2 import Reader

        target = self.path
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            f = _storage_file(self.path)
            if f is None:
                raise ValueError(f"{self.path}: not a rosbag2 bag (no metadata.yaml and no single .mcap/.db3 file)")
            self._note(f"{self.path / 'metadata.yaml'}: missing; reading {f.name} directly")
            target = f
        files = self._mcap_files()
        gates = [(f, mcap_gate(f, self.max_chunk_bytes)) for f in files]
        if any(why for _f, why in gates):
            for f, why in gates:
                if why:  # not a problem by itself: the scanner reports what it cannot read
                    self.notes.append(f"{f}: {why}: read record by record")
            self._fallback = files
            self._scan_schemas()
            return
        try:
            reader = Reader(target)
            reader.open()
        except Exception as exc:  # rosbags ReaderError, sqlite3 errors, yaml errors, ...
            f = self._file() if target.is_dir() else target
            if f.suffix == ".mcap" or files:
                self._note(f"{f}: damaged bag ({_why(exc)})")
                self._fallback = files or [f]
                self._damaged_open = True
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
        for f in self._fallback:
            for kind, rec in self._stream(path=f):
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
        if self._fallback:
            for f in self._fallback:
                yield from self._fallback_messages(f, lost=lost)
            return
        assert self._reader is not None
        conns = [c for c in self._reader.connections if c.topic in self.topics]
        if not conns:
            return
        got: Counter = Counter()  # (topic, log time) delivered, for the scanner to skip
        last_ts, failed = -1, False
        gen = self._reader.messages(connections=conns)
        while True:
            try:
                conn, ts, raw = next(gen)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - any damage: say so, keep what was read
                failed = True
                f = self._file()
                if f.suffix != ".mcap" and not self._mcap_files():
                    self._note(f"{f}: damaged bag after {self.read_count} messages ({_why(exc)}), the rest is lost")
                    return
                self._note(f"{f}: damaged bag after {self.read_count} messages ({_why(exc)})")
                break
            last_ts = max(last_ts, ts)
            got[(conn.topic, ts)] += 1
            self.read_count += 1
            self._per_topic[conn.topic] += 1
            yield BagMessage(conn.topic, conn.msgtype, ts, bytes(raw))
        if not self._mcap_files():
            return
        if failed:  # continue past what rosbags delivered (chunks it delivered entirely are not decompressed)
            yield from self._rescan(got, lost, resume_after=last_ts)
        short = self._shortfall()
        if short:
            note = f"{self.path}: rosbags read fewer messages than the bag declares ({short}); read record by record"
            yield from self._rescan(got, lost)
            left = self._shortfall()
            if left:
                self._note(f"{note}, still missing: {left}")
            else:
                self.notes.append(f"{note}: all found")

    def _shortfall(self) -> str:
        """Declared (metadata.yaml / summary) minus read minus lost, by topic; "" when none is missing."""
        lost = Counter(t for c in self.bad_chunks for t, _n, _ts in (c.messages or ()))
        miss = {t: i.count - self._per_topic[t] - lost[t] for t, i in self.topics.items()
                if i.count - self._per_topic[t] - lost[t] > 0}
        return ", ".join(f"{t} {self._per_topic[t]} of {self.topics[t].count} read" for t in sorted(miss))

    def _rescan(self, got: Counter, lost: bool, resume_after: Optional[int] = None
                ) -> Iterator[Union[BagMessage, LostMessage]]:
        """Messages of the MCAP files that rosbags did not deliver (``got``: its (topic, time) counts)."""
        for f in self._mcap_files():
            for m in self._fallback_messages(f, count=False, lost=lost, resume_after=resume_after):
                key = (m.topic, m.timestamp)
                if got[key] > 0:
                    got[key] -= 1
                    continue
                if isinstance(m, BagMessage):
                    self.read_count += 1
                    self._per_topic[m.topic] += 1
                yield m

    def _fallback_messages(self, f: Path, count: bool = True, lost: bool = False,
                           resume_after: Optional[int] = None) -> Iterator[Union[BagMessage, LostMessage]]:
        for kind, rec in self._stream(messages=True, path=f, resume_after=resume_after):
            if kind == "message":
                if rec.topic in self.topics:
                    self.read_count += count
                    self._per_topic[rec.topic] += count
                    yield rec
            elif kind == "bad_chunk":
                if (f, rec.offset) in self._seen_bad:
                    continue
                self._seen_bad.add((f, rec.offset))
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
        f = path or (self._fallback[0] if self._fallback else self._file())
        n = bad = orphans = 0
        try:
            for kind, rec in scan_mcap(f, resume_after=resume_after, max_chunk_bytes=self.max_chunk_bytes):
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
        if messages and self._fallback and self._damaged_open:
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
             skip_before: Optional[int] = None, cap: int = DEFAULT_MAX_CHUNK_BYTES) -> Iterator[tuple[str, Any]]:
    """Channel / message / bad_chunk / orphan records of ``buf`` (a file body or a chunk); a chunk cut off
    ends quietly. A chunk is checked (size cap, size, CRC when stored, its records against its message
    index) before any of its records is used; one that fails is a BadChunk (with the messages it lost)
    and the scan goes on after it. Chunks that end before ``skip_before`` are skipped."""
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
            if cid not in channels:
                yield "orphan", log_time
            elif length > cap:
                topic, name = channels[cid]
                yield "bad_chunk", BadChunk(start, log_time, log_time, f"is a message record of {length} bytes, "
                                            f"more than max_chunk_bytes {cap}", ((topic, name, log_time),))
            else:
                topic, name = channels[cid]
                yield "message", BagMessage(topic, name, log_time, bytes(body.take(body.left())))
        elif op == 0x06:  # chunk
            yield from _chunk(buf, body, start, cut, schemas, channels, skip_before, cap)
        elif op in (0x0F, 0x02):  # data end / footer: the data section is complete
            return
        # everything else (indexes, statistics, attachments, metadata) is not needed


def _chunk(buf: _Buf, body: _Buf, start: int, cut: bool, schemas: dict, channels: dict,
           skip_before: Optional[int], cap: int) -> Iterator[tuple[str, Any]]:
    """The records of one chunk record (``body``), checked; see ``_records``."""
    t0, t1, size, crc = body.u(8), body.u(8), body.u(8), body.u(4)
    comp = body.s()
    clen = body.u(8)
    if skip_before is not None and t1 < skip_before:
        return  # all its messages were delivered already: not decompressed again
    if size > cap or clen > cap:
        yield "bad_chunk", BadChunk(start, t0, t1, f"declares {max(size, clen)} bytes, more than max_chunk_bytes "
                                    f"{cap} (not decompressed)", _index_after(buf, channels))
        return
    avail = min(clen, body.left())
    data = body.take(avail)
    if avail < clen and not cut:  # a whole record that cannot hold the data its header claims
        yield "bad_chunk", BadChunk(start, t0, t1, f"claims {clen} bytes of data, its record holds {avail}",
                                    _index_after(buf, channels))
        return
    if avail < clen:  # cut off: the complete records of an uncompressed chunk (cannot be checked)
        if comp:
            raise _Damage(f"compressed chunk at byte {start} cut off")
        yield from _records(_Buf(data, f"chunk at byte {start}"), schemas, channels, partial_ok=True, cap=cap)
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
        return
    yield from _checked_chunk(memoryview(data), start, t0, t1, _index_entries_after(buf), schemas, channels)


def _inner(data: memoryview, schemas: dict, channels: dict) -> tuple[list, Optional[int]]:
    """Records of an uncompressed chunk: ([(offset, kind, rec)], offset of a record cut off or None)."""
    out = []
    b = _Buf(data, "chunk")
    while b.left() > 0:
        at = b.i
        if b.left() < 9:
            return out, at
        op, length = b.u(1), b.u(8)
        if length > b.left():
            return out, at
        rec = _Buf(b.take(length), "record")
        try:
            if op == 0x03:
                sid = rec.u(2)
                name, _enc = rec.s(), rec.s()
                schemas[sid] = (name, bytes(rec.take(rec.u(4))).decode("utf-8", "replace"))
            elif op == 0x04:
                cid, sid = rec.u(2), rec.u(2)
                topic, _enc = rec.s(), rec.s()
                name, text = schemas.get(sid, ("", ""))
                channels[cid] = (topic, name)
                out.append((at, "channel", (cid, topic, name, text)))
            elif op == 0x05:
                cid, _seq, log_time, _pub = rec.u(2), rec.u(4), rec.u(8), rec.u(8)
                out.append((at, "message", (cid, log_time, at + 9 + length)))
        except _Damage:
            return out, at
    return out, None


def _message_at(data: memoryview, at: int, cid: int, ts: int, ends: set) -> Optional[bytes]:
    """The payload of the message record the index puts at ``at`` if it is whole and ends where a record
    starts (the next indexed one, a channel / schema record, or the chunk's end); else None."""
    if at + 31 > len(data) or data[at] != 0x05:
        return None
    length = int.from_bytes(data[at + 1:at + 9], "little")
    end = at + 9 + length
    if length < 22 or end > len(data):
        return None
    if int.from_bytes(data[at + 9:at + 11], "little") != cid or int.from_bytes(data[at + 15:at + 23], "little") != ts:
        return None
    if not (end == len(data) or end in ends or data[end] in (0x03, 0x04)):
        return None
    return bytes(data[at + 31:end])


def _checked_chunk(data: memoryview, start: int, t0: int, t1: int, index: Optional[list], schemas: dict,
                   channels: dict) -> Iterator[tuple[str, Any]]:
    """Messages of a decompressed, CRC-checked chunk, held against its message index: a record whose
    length is damaged loses only what the index cannot recover (a BadChunk lists those)."""
    recs, broken = _inner(data, schemas, channels)
    for _at, kind, rec in recs:
        if kind == "channel":
            yield kind, rec
    msgs = [(at, rec) for at, kind, rec in recs if kind == "message"]
    parsed = {at: rec for at, rec in msgs}
    if index is None or (broken is None and {(at, c, t) for at, (c, t, _e) in parsed.items()}
                         == {(at, c, t) for c, t, at in index}):
        for at, (cid, ts, end) in msgs:  # intact (or nothing to hold it against)
            if cid in channels:
                topic, name = channels[cid]
                yield "message", BagMessage(topic, name, ts, bytes(data[at + 31:end]))
            else:
                yield "orphan", ts
        if broken is not None:
            yield "bad_chunk", BadChunk(start, t0, t1, f"has a damaged record at byte {broken} of its {len(data)} "
                                        "bytes (the messages after it are lost; no message index counts them)",
                                        None)
        return
    ends = {at for _c, _t, at in index}
    lost = []
    for cid, ts, at in sorted(index, key=lambda e: e[2]):
        raw = _message_at(data, at, cid, ts, ends)
        topic, name = channels.get(cid, (f"channel {cid}", ""))
        if raw is None:
            lost.append((topic, name, ts))
        elif cid in channels:
            yield "message", BagMessage(topic, name, ts, raw)
        else:
            yield "orphan", ts
    where = f" at byte {broken} of its {len(data)} bytes" if broken is not None else ""
    yield "bad_chunk", BadChunk(start, t0, t1, f"has a damaged record{where}: {len(index) - len(lost)} of the "
                                f"{len(index)} messages its index lists were recovered",
                                tuple(sorted(lost, key=lambda x: x[2])))


def _index_entries_after(buf: _Buf) -> Optional[list[tuple[int, int, int]]]:
    """(channel id, log time, offset in the chunk) of the message index records that follow a chunk (read
    ahead, ``buf`` is not moved); None when there are none."""
    peek = _Buf(buf.d[buf.i:], "message index")
    out: list[tuple[int, int, int]] = []
    found = False
    try:
        while peek.left() > 0 and peek.d[peek.i] == 0x07:
            peek.u(1)
            rec = _Buf(peek.take(peek.u(8)), "message index")
            cid = rec.u(2)
            entries = rec.take(rec.u(4))
            found = True
            out += [(cid, int.from_bytes(entries[j:j + 8], "little"), int.from_bytes(entries[j + 8:j + 16], "little"))
                    for j in range(0, len(entries) - 15, 16)]
    except _Damage:
        return None  # a cut-off index cannot be held against the chunk
    return out if found else None


def _index_after(buf: _Buf, channels: dict) -> Optional[tuple[tuple[str, str, int], ...]]:
    """(topic, type, log time) of a chunk's messages from the message index records that follow it (read
    ahead, ``buf`` is not moved); None when there are none."""
    entries = _index_entries_after(buf)
    if entries is None:
        return None
    out = [(*channels.get(cid, (f"channel {cid}", "")), ts) for cid, ts, _at in entries]
    return tuple(sorted(out, key=lambda x: x[2]))


def _decompress(comp: str, data: bytes, size: int) -> bytes:
    """Decompressed chunk data, never more than ``size`` + 1 bytes whatever the compressed frame claims."""
    try:
        if comp == "zstd":
            import io

            import zstandard

            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) as r:
                out = r.read(size + 1)
        elif comp == "lz4":
            import lz4.frame

            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
        else:
            raise _Damage(f"uses unsupported compression {comp!r}")
    except _Damage:
        raise
    except Exception as exc:  # noqa: BLE001
        raise _Damage(f"does not decompress ({_why(exc)})") from None
    if len(out) > size:
        raise _Damage(f"decompresses to more than the {size} bytes its header says")
    return out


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


def scan_mcap(path: Path, resume_after: Optional[int] = None,
              max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES) -> Iterator[tuple[str, Any]]:
    """Records of an MCAP file in file order: ("channel", (id, topic, type, msgdef)), ("message",
    BagMessage), ("bad_chunk", BadChunk) for a chunk that fails its check (its messages are not yielded)
    and ("orphan", log time) for a message of a channel without a channel record (a chunk or message
    larger than ``max_chunk_bytes`` is a bad chunk, never decompressed); the complete messages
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
                        skip_before=resume_after if channels else None, cap=max_chunk_bytes)


def _peek_frame_size(comp: str, data: memoryview) -> Optional[int]:
    """The content size a zstd / lz4 frame header declares (None: not declared or not readable)."""
    try:
        if comp == "zstd":
            import zstandard

            n = zstandard.get_frame_parameters(bytes(data[:18])).content_size
            return None if n >= (1 << 63) else int(n)
        if comp == "lz4" and len(data) >= 15 and bytes(data[:4]) == b"\x04\x22\x4d\x18" and data[4] & 0x08:
            return int.from_bytes(data[6:14], "little")
    except Exception:  # noqa: BLE001
        return None
    return None


def _chunk_consistent(view: memoryview, start: int, size: int, after: int) -> bool:
    """Whether the records of an uncompressed chunk (data at ``start``, ``size`` bytes) chain exactly to its
    end and their message offsets are those of the message index records at ``after`` (rosbags writes no
    CRC, and trusts each length it reads: one damaged length shifts every record after it)."""
    offsets = []
    i = 0
    while i < size:
        if i + 9 > size:
            return False
        op = view[start + i]
        length = int.from_bytes(view[start + i + 1:start + i + 9], "little")
        if op not in (0x03, 0x04, 0x05) or i + 9 + length > size:
            return False
        if op == 0x05:
            offsets.append(i)
        i += 9 + length
    index = _index_entries_after(_at(view, after))
    return index is None or sorted(o for _c, _t, o in index) == offsets


def _at(view: memoryview, i: int) -> _Buf:
    b = _Buf(view, "file")
    b.i = i
    return b


def mcap_gate(path: Path, max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES) -> Optional[str]:
    """Why an MCAP file must be read by the record scanner instead of rosbags (None: rosbags may read it).

    Walks the top-level records (chunk headers, never their data): a chunk or message above the cap,
    a compressed frame that declares another size than its chunk (rosbags decompresses to what the frame
    says, unbounded) or may expand beyond the cap, or a channel the data uses (message index, channel
    record) that the summary does not list (rosbags then reads none of its messages)."""
    import mmap

    try:
        with open(path, "rb") as fh:
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return None
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        return None
    view = memoryview(mm)
    summary: dict = {}
    _summary_channels(view, {}, summary)
    used: set = set()
    b = _Buf(view, "file")
    b.i = len(MCAP_MAGIC)
    try:
        while b.left() >= 9:
            at, op, length = b.i, b.u(1), b.u(8)
            if length > b.left():
                break  # cut off: rosbags fails, the scanner takes over
            if op == 0x06:
                h = _Buf(view[b.i:b.i + min(length, 4096)], "chunk")
                _t0, _t1, size, _crc = h.u(8), h.u(8), h.u(8), h.u(4)
                comp, clen = h.s(), h.u(8)
                if size > max_chunk_bytes or clen > max_chunk_bytes:
                    return f"its chunk at byte {at} declares {max(size, clen)} bytes, more than max_chunk_bytes " \
                           f"{max_chunk_bytes}"
                if not comp and not _chunk_consistent(view, b.i + h.i, size, b.i + length):
                    return f"its chunk at byte {at} has records that disagree with their lengths or its index"
                if comp:
                    declared = _peek_frame_size(comp, view[b.i + h.i:b.i + h.i + min(clen, 32)])
                    if declared != size and not (comp == "lz4" and declared is None and clen * 256 <= max_chunk_bytes):
                        return f"its {comp} chunk at byte {at} does not declare the {size} bytes of its header"
            elif op == 0x05 and length > max_chunk_bytes:
                return f"its message at byte {at} is {length} bytes, more than max_chunk_bytes {max_chunk_bytes}"
            elif op in (0x04, 0x07):
                used.add(int.from_bytes(view[b.i:b.i + 2], "little"))
            elif op in (0x0F, 0x02):
                break
            b.i += length
    except _Damage:
        pass
    missing = sorted(used - set(summary))
    n = len(view)
    footer = n >= 45 and bytes(view[n - 8:]) == MCAP_MAGIC and view[n - 37] == 0x02
    if missing and footer:  # (no footer: rosbags cannot open the file, the scanner is used anyway)
        return f"its data uses channel(s) {', '.join(map(str, missing))} that its summary does not list"
    return None
