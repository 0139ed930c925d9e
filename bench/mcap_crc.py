"""Cost of checking MCAP chunk CRCs in the replay bag reader (``objcd_ros.bags.reader``).

A bag of N 640x360 bgr8 images + poses is written with rosbags (which stores no chunk
CRC), then given the CRCs ros2 bag stores; the same bag with CRC 0 is the baseline.
Timed (best of 5, file in the page cache): a full ``BagReader`` read (rosbags, which
checks every chunk's CRC itself), a full ``scan_mcap`` read (the record scanner of
damaged bags, which checks them since the CRC change), and what a separate
open-time pre-scan (read every chunk, decompress, CRC32) would cost; uncompressed and
zstd chunks. Run:
    PYTHONPATH=. python bench/mcap_crc.py [--frames 300]
"""
from __future__ import annotations

import argparse
import mmap
import shutil
import tempfile
import time
import zlib
from pathlib import Path


def _records(data):
    """(opcode, body start) of the data section of an MCAP file."""
    i = 8
    while i < len(data):
        op, length = data[i], int.from_bytes(data[i + 1:i + 9], "little")
        yield op, i + 9
        if op == 0x0F:
            return
        i += 9 + length


def _chunk(data, body):
    """(uncompressed_crc position, compression, data start, data size) of a chunk record body."""
    n = int.from_bytes(data[body + 28:body + 32], "little")
    comp = bytes(data[body + 32:body + 32 + n]).decode()
    return body + 24, comp, body + 40 + n, int.from_bytes(data[body + 32 + n:body + 40 + n], "little")


def _raw(view, comp, start, size):
    import zstandard

    data = view[start:start + size]
    return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=1 << 27) if comp else data


def _set_crcs(f: Path, zero: bool) -> int:
    data = bytearray(f.read_bytes())
    n = 0
    for op, body in list(_records(data)):
        if op == 0x06:
            at, comp, start, size = _chunk(data, body)
            data[at:at + 4] = (0 if zero else zlib.crc32(_raw(data, comp, start, size))).to_bytes(4, "little")
            n += 1
    f.write_bytes(bytes(data))
    return n


def _write(path: Path, frames: int, zstd: bool) -> None:
    import numpy as np
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from objcd_ros.data.synth_bag import _Msgs

    msgs = _Msgs()
    base = np.random.default_rng(0).integers(0, 255, (360, 640, 3), dtype=np.uint8)
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if zstd:
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        cp = w.add_connection("/camera/pose", "geometry_msgs/msg/PoseStamped", typestore=msgs.ts)
        ci = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=msgs.ts)
        for i in range(frames):
            ns = 1_700_000_000_000_000_000 + i * 100_000_000
            w.write(cp, ns, msgs.pose(ns, np.eye(4)))
            w.write(ci, ns, msgs.image(ns, "cam", np.roll(base, i, axis=1)))


def _best(fn, k: int = 5) -> float:
    out = []
    for _ in range(k):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    from objcd_ros.bags.reader import BagReader, scan_mcap

    def read(path):
        r = BagReader(path)
        n = sum(1 for _ in r.messages())
        assert r.problem is None and n == 2 * args.frames, r.problem
        r.close()

    def scan(f):
        assert sum(1 for k, _ in scan_mcap(f) if k == "message") == 2 * args.frames

    def prescan(f):
        with open(f, "rb") as fh:
            view = memoryview(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ))
        for op, body in _records(view):
            if op == 0x06:
                zlib.crc32(_raw(view, *_chunk(view, body)[1:]))

    root = Path(tempfile.mkdtemp(prefix="mcap_crc_"))
    try:
        for comp in ("none", "zstd"):
            bags = {}
            for crc in ("crc", "crc0"):
                p = root / f"{comp}_{crc}"
                _write(p, args.frames, comp == "zstd")
                (f,) = p.glob("*.mcap")
                chunks = _set_crcs(f, zero=crc == "crc0")
                bags[crc] = (p, f)
            mb = bags["crc"][1].stat().st_size / 1e6
            t = {f"{name} {crc}": _best(lambda: fn(bags[crc][i]))
                 for name, fn, i in (("BagReader", read, 0), ("scan_mcap", scan, 1)) for crc in ("crc", "crc0")}
            t["pre-scan"] = _best(lambda: prescan(bags["crc"][1]))
            print(f"{comp}: {args.frames} frames, {mb:.0f} MB, {chunks} chunks: "
                  + ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in t.items()))
    finally:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
