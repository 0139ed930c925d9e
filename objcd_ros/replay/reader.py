"""A rosbag2 reader (MCAP and sqlite3, via rosbags) that survives damaged bags.

``BagReader(path)`` opens a bag folder, a ``.mcap`` or a ``.db3`` file. A bag that
rosbags cannot open or finish (no ``metadata.yaml``, a truncated MCAP without its
summary, a corrupted chunk, a malformed sqlite file) is read as far as it can be:
an MCAP is then scanned record by record with the ``mcap`` stream reader up to the
damage. ``problem`` holds one line naming the file and what was lost, and
``messages()`` yields everything that could be read, in time order for intact bags
and in file order after damage. No rclpy.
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
        self._fallback: Optional[Path] = None  # MCAP file scanned with the stream reader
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
                topic, msgtype, msgdef = rec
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
                for m in self._fallback_messages(f):
                    if m.timestamp > last_ts or (m.timestamp == last_ts and m.topic not in topics_at_last):
                        yield m
                return
            if ts != last_ts:
                last_ts, topics_at_last = ts, set()
            topics_at_last.add(conn.topic)
            self.read_count += 1
            yield BagMessage(conn.topic, conn.msgtype, ts, bytes(raw))

    def _fallback_messages(self, f: Optional[Path] = None) -> Iterator[BagMessage]:
        for kind, rec in self._stream(messages=True, path=f):
            if kind == "message" and rec[0] in self.topics:
                self.read_count += 1
                yield BagMessage(*rec)

    def _stream(self, messages: bool = False, path: Optional[Path] = None) -> Iterator[tuple[str, Any]]:
        """(kind, record) pairs of an MCAP read sequentially; damage ends it with a note."""
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        f = path or self._fallback or self._file()
        schemas: dict[int, tuple[str, str]] = {}
        chans: dict[int, tuple[str, str]] = {}
        n = 0
        with open(f, "rb") as fh:
            try:
                for rec in StreamReader(fh, skip_magic=False, validate_crcs=True).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = (rec.name, rec.data.decode("utf-8", "replace"))
                    elif isinstance(rec, Channel):
                        name, text = schemas.get(rec.schema_id, ("", ""))
                        chans[rec.id] = (rec.topic, name)
                        yield "channel", (rec.topic, name, text)
                    elif messages and isinstance(rec, Message) and rec.channel_id in chans:
                        topic, name = chans[rec.channel_id]
                        n += 1
                        yield "message", (topic, name, rec.log_time, bytes(rec.data))
            except Exception as exc:  # noqa: BLE001 - truncated record, bad CRC, garbage
                if messages:
                    self._note(f"read {n} messages before the damage ({_why(exc)}), the rest is lost")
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
