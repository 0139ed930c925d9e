"""Small crafted hostile inputs (tests and bench/attack_memory.py): images that lie about their size,
MCAP files with a chunk bomb or a damaged record, boxes far larger than the image."""
from __future__ import annotations

import struct
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
T0, DT = 1_700_000_000_000_000_000, 100_000_000


# ---------------------------------------------------------------- images
def small_jpeg(w: int = 32, h: int = 24) -> bytes:
    import cv2

    img = (np.arange(w * h * 3) % 251).astype(np.uint8).reshape(h, w, 3)
    return cv2.imencode(".jpg", img)[1].tobytes()


def jpeg_late_sof(w: int, h: int, app_bytes: int = 65533) -> bytes:
    """A JPEG whose frame header (SOF) claims w x h and sits after a 64 KiB APP1 segment."""
    data = bytearray(small_jpeg())
    i = 2
    while True:  # find the SOF0 of the real image and patch its size
        marker, length = data[i + 1], struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker == 0xC0:
            data[i + 5:i + 9] = struct.pack(">HH", h, w)
            break
        i += 2 + length
    app = b"\xff\xe1" + struct.pack(">H", app_bytes + 2) + bytes(app_bytes)
    return bytes(data[:2]) + app + bytes(data[2:])


def png_claiming(w: int, h: int) -> bytes:
    import zlib

    import cv2

    data = bytearray(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    ihdr = b"IHDR" + struct.pack(">II", w, h) + bytes(data[24:29])
    data[12:29] = ihdr
    data[29:33] = struct.pack(">I", zlib.crc32(ihdr) & 0xFFFFFFFF)
    return bytes(data)


# ---------------------------------------------------------------- MCAP records
def _s(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def rec(op: int, body: bytes) -> bytes:
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def header() -> bytes:
    return rec(0x01, _s("ros2") + _s("attacks"))


def schema(sid: int, name: str, text: str = "") -> bytes:
    t = text.encode()
    return rec(0x03, struct.pack("<H", sid) + _s(name) + _s("ros2msg") + struct.pack("<I", len(t)) + t)


def channel(cid: int, sid: int, topic: str) -> bytes:
    return rec(0x04, struct.pack("<HH", cid, sid) + _s(topic) + _s("cdr") + struct.pack("<I", 0))


def message_header(cid: int, ts: int, payload_len: int) -> bytes:
    return bytes([0x05]) + struct.pack("<Q", 22 + payload_len) + struct.pack("<HIQQ", cid, 0, ts, ts)


def chunk(records: bytes, t0: int, t1: int, comp: str = "", compressed: Optional[bytes] = None,
          size: Optional[int] = None) -> bytes:
    data = records if compressed is None else compressed
    size = len(records) if size is None else size
    return rec(0x06, struct.pack("<QQQI", t0, t1, size, 0) + _s(comp) + struct.pack("<Q", len(data)) + data)


def message_index(cid: int, entries: Sequence[Tuple[int, int]]) -> bytes:
    body = b"".join(struct.pack("<QQ", ts, off) for ts, off in entries)
    return rec(0x07, struct.pack("<HI", cid, len(body)) + body)


def chunk_index(t0: int, t1: int, start: int, length: int, idx: List[Tuple[int, int]], idx_len: int, comp: str,
                csize: int, usize: int) -> bytes:
    off = b"".join(struct.pack("<HQ", c, o) for c, o in idx)
    return rec(0x08, struct.pack("<QQQQ", t0, t1, start, length) + struct.pack("<I", len(off)) + off
               + struct.pack("<Q", idx_len) + _s(comp) + struct.pack("<QQ", csize, usize))


def statistics(n: int, n_chunks: int, t0: int, t1: int, counts: dict) -> bytes:
    c = b"".join(struct.pack("<HQ", k, v) for k, v in sorted(counts.items()))
    return rec(0x0B, struct.pack("<QHIIII", n, 1, len(counts), 0, 0, n_chunks) + struct.pack("<QQ", t0, t1)
               + struct.pack("<I", len(c)) + c)


def footer(summary_start: int) -> bytes:
    return rec(0x02, struct.pack("<QQI", summary_start, 0, 0)) + MAGIC


def zstd_chunk_bomb(path: Path, topic: str = "/camera/image_raw", msgtype: str = "sensor_msgs/msg/Image",
                    payload: int = 1 << 30) -> Path:
    """An MCAP (about 33 kB) whose one zstd chunk holds one message of ``payload`` zero bytes, listed in the
    summary like any chunk (chunk index, statistics): a reader that trusts it allocates over a GiB."""
    import zstandard

    head = message_header(1, T0, payload)
    size = len(head) + payload
    c = zstandard.ZstdCompressor(level=3).compressobj(size=size)
    zero = bytes(1 << 20)
    parts = [c.compress(head)] + [c.compress(zero) for _ in range(payload >> 20)]
    z = b"".join(parts) + c.flush()
    body = MAGIC + header() + schema(1, msgtype) + channel(1, 1, topic)
    at = len(body)
    ch = chunk(b"", T0, T0, "zstd", z, size)
    idx_at = at + len(ch)
    mi = message_index(1, [(T0, 0)])
    body += ch + mi + rec(0x0F, struct.pack("<I", 0))
    summary_start = len(body)
    body += (schema(1, msgtype) + channel(1, 1, topic)
             + chunk_index(T0, T0, at, len(ch), [(1, idx_at)], len(mi), "zstd", len(z), size)
             + statistics(1, 1, T0, T0, {1: 1}))
    body += footer(summary_start)
    path.write_bytes(body)
    return path


def corrupt_record_length(f: Path, message_number: int, delta: int = 7) -> Tuple[int, int]:
    """Add ``delta`` to the length of the ``message_number``-th message record inside the uncompressed chunks
    of an MCAP file (rosbags writes no chunk CRC, so nothing else notices); returns (chunk start, offset)."""
    data = bytearray(f.read_bytes())
    i, seen = 8, 0
    while i < len(data):
        op, length = data[i], int.from_bytes(data[i + 1:i + 9], "little")
        if op == 0x0F:
            break
        if op == 0x06:
            body = i + 9
            n = int.from_bytes(data[body + 28:body + 32], "little")
            assert data[body + 32:body + 32 + n] == b"", "uncompressed chunks only"
            start = body + 40 + n
            size = int.from_bytes(data[body + 16:body + 24], "little")
            j = start
            while j < start + size:
                rop, rlen = data[j], int.from_bytes(data[j + 1:j + 9], "little")
                if rop == 0x05:
                    if seen == message_number:
                        data[j + 1:j + 9] = (rlen + delta).to_bytes(8, "little")
                        f.write_bytes(bytes(data))
                        return i, j - start
                    seen += 1
                j += 9 + rlen
        i += 9 + length
    raise ValueError(f"{f} has fewer than {message_number + 1} messages in chunks")


def drive_bag(path: Path, frames: int, size: Tuple[int, int] = (64, 48)) -> List[int]:
    """A bag of ``frames`` distinct bgr8 images on /camera/image_raw (rosbags, uncompressed chunks, no chunk
    CRC); returns their stamps."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from objcd_ros.data.synth_bag import _Msgs

    msgs = _Msgs()
    w, h = size
    stamps = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        ci = writer.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=msgs.ts)
        for i in range(frames):
            ns = T0 + i * DT
            stamps.append(ns)
            img = ((np.arange(w * h * 3) + 7 * i) % 251).astype(np.uint8).reshape(h, w, 3)
            writer.write(ci, ns, msgs.image(ns, "cam", img))
    return stamps
