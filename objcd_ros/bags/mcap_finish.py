"""Finish an MCAP file whose writer failed (disk full, file size limit): readable again, in place.

``finish_mcap(path)`` keeps the file's complete records up to the last whole chunk (and its
message indexes), cuts the rest off (which frees the space the summary needs) and appends a data
end, a summary (schemas, channels, chunk indexes, statistics, summary offsets) and the footer, so
the ``mcap`` reader, rosbags and ``BagReader`` open it. It returns what the file now holds by
topic; ``write_metadata`` writes the rosbag2 ``metadata.yaml`` for it. No rclpy.
"""
from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Tuple

MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Finished:
    """What a finished MCAP holds: per channel (topic, type, count), time range, chunks kept, bytes cut."""

    channels: Dict[int, Tuple[str, str, int]] = field(default_factory=dict)
    start: int = 0
    end: int = 0
    chunks: int = 0
    cut_bytes: int = 0
    qos: Dict[int, str] = field(default_factory=dict)  # channel id -> offered_qos_profiles
    hashes: Dict[int, str] = field(default_factory=dict)  # channel id -> type_description_hash

    @property
    def message_count(self) -> int:
        return sum(c for _t, _n, c in self.channels.values())


def _rec(op: int, body: bytes) -> bytes:
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def _walk_chunk(data: bytes, schemas: Dict[int, bytes], names: Dict[int, str], channels: Dict[int, bytes],
                counts: Dict[int, int], info: Finished) -> None:
    from .reader import _Buf

    b = _Buf(data, "chunk")
    while b.left() >= 9:
        op, length = b.u(1), b.u(8)
        body = bytes(b.take(length))
        if op == 0x03:
            sid = struct.unpack_from("<H", body)[0]
            schemas[sid] = _rec(op, body)
            nb = _Buf(body[2:], "schema")
            names[sid] = nb.s()
        elif op == 0x04:
            cb = _Buf(body, "channel")
            cid, sid = cb.u(2), cb.u(2)
            topic, _enc = cb.s(), cb.s()
            meta = cb.take(cb.u(4))
            mb = _Buf(meta, "metadata")
            while mb.left() > 0:
                k, v = mb.s(), mb.s()
                if k == "offered_qos_profiles":
                    info.qos[cid] = v
                elif k == "type_description_hash":
                    info.hashes[cid] = v
            channels[cid] = _rec(op, body)
            info.channels[cid] = (topic, names.get(sid, ""), 0)
        elif op == 0x05:
            cid, _seq, ts = struct.unpack_from("<HIQ", body)
            counts[cid] = counts.get(cid, 0) + 1
            info.start = ts if not info.start else min(info.start, ts)
            info.end = max(info.end, ts)


def finish_mcap(path: Path) -> Finished:
    """Cut ``path`` after its last whole chunk and append a summary and footer (see the module docstring)."""
    from .reader import _Buf, _Damage, _decompress

    data = Path(path).read_bytes()
    if data[:8] != MAGIC:
        raise ValueError(f"{path}: not an MCAP file (no magic)")
    info = Finished()
    schemas: Dict[int, bytes] = {}
    names: Dict[int, str] = {}
    channels: Dict[int, bytes] = {}
    counts: Dict[int, int] = {}
    chunk_index: List[bytes] = []
    b = _Buf(data, "file")
    b.i = 8
    good = 8
    pending = None  # (chunk start, chunk length, header fields) waiting for its message indexes
    offsets: List[Tuple[int, int]] = []
    while b.left() >= 9:
        at = b.i
        op, length = b.u(1), b.u(8)
        if length > b.left() or op in (0x0F, 0x02):
            break
        body = bytes(b.take(length))
        if op != 0x07 and pending is not None:
            chunk_index.append(_chunk_index(pending, offsets, at))
            pending, offsets, good = None, [], at
        if op == 0x06:
            t0, t1, size, _crc = struct.unpack_from("<QQQI", body)
            cb = _Buf(body[28:], "chunk")
            comp, clen = cb.s(), cb.u(8)
            try:
                raw = _decompress(comp, bytes(cb.take(clen)), size) if comp else bytes(cb.take(clen))
                _walk_chunk(raw, schemas, names, channels, counts, info)
            except _Damage:
                break
            pending = (at, 9 + length, t0, t1, comp, clen, size)
            info.chunks += 1
        elif op == 0x07:
            offsets.append((struct.unpack_from("<H", body)[0], at))
            good = b.i
        else:
            good = b.i
    if pending is not None:  # the last chunk: its message indexes are those that were written whole
        chunk_index.append(_chunk_index(pending, offsets, good if offsets else pending[0] + pending[1]))
        good = max(good, pending[0] + pending[1])
    info.channels = {cid: (t, n, counts.get(cid, 0)) for cid, (t, n, _c) in info.channels.items()}
    info.cut_bytes = len(data) - good
    _append_summary(Path(path), good, schemas, channels, chunk_index, info)
    return info


def _chunk_index(pending: tuple, offsets: List[Tuple[int, int]], index_end: int) -> bytes:
    at, length, t0, t1, comp, clen, size = pending
    off = b"".join(struct.pack("<HQ", cid, o) for cid, o in offsets)
    c = comp.encode()
    return (struct.pack("<QQQQ", t0, t1, at, length) + struct.pack("<I", len(off)) + off
            + struct.pack("<Q", index_end - at - length) + struct.pack("<I", len(c)) + c
            + struct.pack("<QQ", clen, size))


def _append_summary(path: Path, good: int, schemas: Dict[int, bytes], channels: Dict[int, bytes],
                    chunk_index: List[bytes], info: Finished) -> None:
    with open(path, "r+b") as fh:
        fh.truncate(good)
        fh.seek(good)
        fh.write(_rec(0x0F, struct.pack("<I", 0)))
        summary_start = fh.tell()
        groups = [(0x03, b"".join(schemas.values())), (0x04, b"".join(channels.values())),
                  (0x08, b"".join(_rec(0x08, c) for c in chunk_index))]
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, (_t, _n, n) in sorted(info.channels.items()))
        stats = (struct.pack("<QHIIII", info.message_count, len(schemas), len(channels), 0, 0, len(chunk_index))
                 + struct.pack("<QQ", info.start, info.end) + struct.pack("<I", len(counts)) + counts)
        groups.append((0x0B, _rec(0x0B, stats)))
        summary = bytearray()
        where = []
        for op, blob in groups:
            if blob:
                where.append((op, summary_start + len(summary), len(blob)))
                summary += blob
        offsets_start = summary_start + len(summary)
        for op, start, length in where:
            summary += _rec(0x0E, bytes([op]) + struct.pack("<QQ", start, length))
        footer_head = bytes([0x02]) + struct.pack("<Q", 20) + struct.pack("<QQ", summary_start, offsets_start)
        crc = zlib.crc32(bytes(summary) + footer_head)
        fh.write(bytes(summary) + footer_head + struct.pack("<I", crc) + MAGIC)
        fh.flush()
        os.fsync(fh.fileno())


def write_metadata(bag: Path, mcap: Path, info: Finished) -> None:
    """rosbag2 metadata.yaml (version 9) for a finished MCAP ``mcap`` inside the folder ``bag``."""
    import yaml

    dur = max(0, info.end - info.start)
    n = info.message_count
    topics = [{"topic_metadata": {"name": t, "type": name, "serialization_format": "cdr",
                                  "offered_qos_profiles": info.qos.get(cid, "[]"),
                                  "type_description_hash": info.hashes.get(cid, "")},
               "message_count": count} for cid, (t, name, count) in sorted(info.channels.items())]
    meta = {"rosbag2_bagfile_information": {
        "version": 9, "storage_identifier": "mcap", "relative_file_paths": [mcap.name],
        "duration": {"nanoseconds": dur}, "starting_time": {"nanoseconds_since_epoch": info.start},
        "message_count": n, "topics_with_message_count": topics, "compression_format": "",
        "compression_mode": "", "files": [{"path": mcap.name, "starting_time": {"nanoseconds_since_epoch": info.start},
                                           "duration": {"nanoseconds": dur}, "message_count": n}],
        "custom_data": None, "ros_distro": "rosbags"}}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta, default_flow_style=False))
