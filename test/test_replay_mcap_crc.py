"""MCAP chunk checks of the replay bag reader: a chunk that fails its CRC (or does not decompress) is
reported (offset, log-time range, messages lost) and none of its messages is passed on; the other
chunks are read; the independent mcap reader agrees. rosbags writes no chunk CRC (0), so the bags are
written with rosbags and then given the CRCs ros2 bag / the mcap writers store."""
import zlib

import numpy as np
import pytest

from objcd_ros.bags.reader import BagMessage, BagReader, LostMessage

IMAGE, POSE = "/camera/image_raw", "/camera/pose"
FRAMES = 9  # 480x280 bgr8 images (403 kB): rosbags closes a chunk past 1 MiB, so 3 frames a chunk
T0, DT = 1_700_000_000_000_000_000, 100_000_000


def _write_bag(path, zstd: bool) -> None:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from objcd_ros.data.synth_bag import _Msgs

    msgs = _Msgs()
    base = (np.arange(280 * 480 * 3, dtype=np.int64) % 251).astype(np.uint8).reshape(280, 480, 3)
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if zstd:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        cp = writer.add_connection(POSE, "geometry_msgs/msg/PoseStamped", typestore=msgs.ts)
        ci = writer.add_connection(IMAGE, "sensor_msgs/msg/Image", typestore=msgs.ts)
        for i in range(FRAMES):  # pose first: a chunk closes after an image, so chunks do not share a time
            ns = T0 + i * DT
            writer.write(cp, ns, msgs.pose(ns, np.eye(4)))
            writer.write(ci, ns, msgs.image(ns, "cam", base + np.uint8(i)))


def _records(data):
    """(opcode, record start, body start, body length) of the data section of an MCAP file."""
    i = 8
    while i < len(data):
        op, length = data[i], int.from_bytes(data[i + 1:i + 9], "little")
        yield op, i, i + 9, length
        if op == 0x0F:  # data end
            return
        i += 9 + length


def _chunk_data(data, body):
    """(uncompressed_crc position, compression, compressed data start, compressed size) of a chunk."""
    n = int.from_bytes(data[body + 28:body + 32], "little")
    comp = bytes(data[body + 32:body + 32 + n]).decode()
    size = int.from_bytes(data[body + 32 + n:body + 40 + n], "little")
    return body + 24, comp, body + 40 + n, size


def _add_crcs(f) -> None:
    """Store each chunk's uncompressed_crc, as ros2 bag (the mcap C++ writer) does."""
    import zstandard

    data = bytearray(f.read_bytes())
    for op, _, body, _ in list(_records(data)):
        if op == 0x06:
            at, comp, start, size = _chunk_data(data, body)
            raw = bytes(data[start:start + size])
            raw = zstandard.ZstdDecompressor().decompress(raw, max_output_size=1 << 26) if comp else raw
            data[at:at + 4] = zlib.crc32(raw).to_bytes(4, "little")
    f.write_bytes(bytes(data))


def _chunks(f):
    """The chunk indexes of the independent mcap reader."""
    from mcap.reader import make_reader

    with open(f, "rb") as fh:
        return sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _flip(f, chunk) -> None:
    """One byte inverted in the middle of a chunk's (compressed) data."""
    data = bytearray(f.read_bytes())
    _, _, start, size = _chunk_data(data, chunk.chunk_start_offset + 9)
    data[start + size // 2] ^= 0xFF
    f.write_bytes(bytes(data))


def _mcap_messages(f, **window):
    """(topic, log time, bytes) of the independent mcap reader, chunk CRCs checked."""
    from mcap.reader import make_reader

    with open(f, "rb") as fh:
        return [(c.topic, m.log_time, bytes(m.data))
                for _, c, m in make_reader(fh, validate_crcs=True).iter_messages(**window)]


def _read(path, lost=False):
    r = BagReader(path)
    msgs = list(r.messages(lost=lost))
    r.close()
    return r, msgs


def _key(msgs):
    return [(m.topic, m.timestamp, m.raw) for m in msgs if isinstance(m, BagMessage)]


@pytest.fixture(scope="module", params=["none", "zstd"])
def intact(request, tmp_path_factory):
    """A bag folder with three chunks with stored CRCs, its .mcap and every message (read before damage)."""
    path = tmp_path_factory.mktemp(request.param) / "drive"
    _write_bag(path, zstd=request.param == "zstd")
    (f,) = path.glob("*.mcap")
    _add_crcs(f)
    r, msgs = _read(path)
    return path, f, msgs, request.param


def _copy(intact, tmp_path):
    import shutil

    path, f, msgs, comp = intact
    shutil.copytree(path, tmp_path / "drive")
    return tmp_path / "drive", tmp_path / "drive" / f.name, msgs, comp


def test_intact_bag_with_chunk_crcs_has_no_problem(intact, tmp_path):
    path, f, msgs, _ = intact
    chunks = _chunks(f)
    assert len(chunks) == 3
    r, again = _read(path, lost=True)
    assert r.problem is None and r.bad_chunks == [] and r.lost_count == 0
    assert len(msgs) == 2 * FRAMES == r.read_count and _key(again) == _key(msgs)
    assert _mcap_messages(f) == _key(msgs)  # the stored CRCs are right: mcap checks them too
    # the record scanner (the path of damaged bags) checks them too, without complaint
    path, f, msgs, _ = _copy(intact, tmp_path)
    (end,) = [at for op, at, _, _ in _records(f.read_bytes()) if op == 0x0F]
    f.write_bytes(f.read_bytes()[:end])  # the data section only: no summary, rosbags cannot open it
    r, scanned = _read(path)
    assert _key(scanned) == _key(msgs) and r.bad_chunks == []
    assert r.problem.startswith(f"{f}: damaged bag (") and r.problem.endswith(
        "; read all 18 messages (only the index was missing)")


def _where(msgs):
    return sorted((m.topic, m.msgtype, m.timestamp) for m in msgs)


def _check_bad_middle_chunk(path, f, msgs, comp, chunk):
    gone = [m for m in msgs if chunk.message_start_time <= m.timestamp <= chunk.message_end_time]
    assert len(gone) == 6
    r, got = _read(path, lost=True)
    lost = [m for m in got if isinstance(m, LostMessage)]
    # its messages are not passed on, those of the other chunks are
    assert _key(got) == [k for k in _key(msgs) if k not in _key(gone)] and r.read_count == 12
    # each lost one is accounted for: topic, type and time from the message index after the chunk
    assert _where(lost) == _where(gone)
    assert r.lost_count == 6 and [c.offset for c in r.bad_chunks] == [chunk.chunk_start_offset]
    # one line naming the file and the chunk: byte offset, log-time range, messages lost
    t0, t1 = chunk.message_start_time, chunk.message_end_time
    line = (f"{f}: chunk at byte {chunk.chunk_start_offset} (log time {t0 // 10**9}.{t0 % 10**9:09d}.."
            f"{t1 // 10**9}.{t1 % 10**9:09d} s) ")
    assert r.problem and "\n" not in r.problem and line in r.problem
    assert f"its 6 messages ({IMAGE} 3, {POSE} 3) are skipped" in r.problem
    if comp == "none":
        assert "fails its CRC check (stored 0x" in r.problem
    assert all(m.why.startswith(line) for m in lost)
    return r


def test_chunk_failing_its_crc_is_reported_and_skipped(intact, tmp_path):
    from mcap.stream_reader import CRCValidationError

    path, f, msgs, comp = _copy(intact, tmp_path)
    chunk = _chunks(f)[1]
    _flip(f, chunk)
    r = _check_bad_middle_chunk(path, f, msgs, comp, chunk)
    assert "damaged bag after 6 messages" in r.problem  # rosbags stopped there (it checks CRCs itself)
    # the independent mcap reader: the bad chunk fails, the others read the same
    with pytest.raises(CRCValidationError if comp == "none" else Exception):
        _mcap_messages(f)
    rest = (_mcap_messages(f, ending_before=chunk.message_start_time)
            + _mcap_messages(f, starting_after=chunk.message_end_time))
    assert rest == [(m.topic, m.timestamp, m.raw) for m in msgs
                    if not chunk.message_start_time <= m.timestamp <= chunk.message_end_time]
    # only the wanted topics count
    r = BagReader(path, [POSE])
    assert len(list(r.messages())) == 6 and r.lost_count == 3
    assert f"its 3 messages ({POSE} 3) and 3 of other topics are skipped" in r.problem


def test_bad_chunk_in_a_bag_without_summary(intact, tmp_path):
    """No summary (cut after the data section): the record scanner does the whole read and checks too."""
    path, f, msgs, comp = _copy(intact, tmp_path)
    chunk = _chunks(f)[1]
    _flip(f, chunk)
    (end,) = [at for op, at, _, _ in _records(f.read_bytes()) if op == 0x0F]
    f.write_bytes(f.read_bytes()[:end])
    r = _check_bad_middle_chunk(path, f, msgs, comp, chunk)
    assert r.problem.startswith(f"{f}: damaged bag (") and "read the 12 messages of the intact chunks" in r.problem


def test_bad_first_chunk_keeps_the_channels_of_the_summary(intact, tmp_path):
    """The first chunk holds the channel records; the summary's copy lets the rest be read."""
    path, f, msgs, comp = _copy(intact, tmp_path)
    chunk = _chunks(f)[0]
    _flip(f, chunk)
    r, got = _read(path)
    assert _key(got) == _key(msgs)[6:] and r.lost_count == 6 and "damaged bag after 0 messages" in r.problem


def test_replay_counts_the_frames_of_a_bad_chunk(intact, tmp_path):
    """objcd replay's frame source: a lost image is a bad_chunk skip at its bag time (played = processed
    + skipped holds), not a missing frame."""
    from objcd_ros.pipeline import params as P
    from objcd_ros.pipeline.skip import SkipReason
    from objcd_ros.replay.offline import _FrameSource

    path, f, msgs, comp = _copy(intact, tmp_path)
    chunk = _chunks(f)[2]
    _flip(f, chunk)
    problems = []
    src = _FrameSource(str(path), IMAGE, "", POSE, "", P.defaults(), problems)
    out = list(src.frames())
    assert len(out) == FRAMES
    skipped = [(ns, fr) for ns, fr, _ in out if isinstance(fr, tuple)]
    assert [ns for ns, _ in skipped] == [T0 + i * DT for i in (6, 7, 8)]
    assert all(fr[0] is SkipReason.BAD_CHUNK and f"chunk at byte {chunk.chunk_start_offset}" in fr[1]
               for _, fr in skipped)
    assert len(problems) == 2 and all(f"chunk at byte {chunk.chunk_start_offset}" in p for p in problems)


def test_chunk_claiming_more_data_than_its_record_holds_is_bad(intact, tmp_path):
    """A damaged chunk header (data size past the record's end) in a bag read by the record scanner: the
    chunk is skipped, not taken as cut off with the following records read as its data."""
    path, f, msgs, comp = _copy(intact, tmp_path)
    chunk = _chunks(f)[1]
    data = bytearray(f.read_bytes())
    (end,) = [at for op, at, _, _ in _records(data) if op == 0x0F]
    at = _chunk_data(data, chunk.chunk_start_offset + 9)[2] - 8
    data[at:at + 8] = (int.from_bytes(data[at:at + 8], "little") + 1).to_bytes(8, "little")
    f.write_bytes(bytes(data[:end]))
    r, got = _read(path)
    assert _key(got) == [(m.topic, m.timestamp, m.raw) for m in msgs
                         if not chunk.message_start_time <= m.timestamp <= chunk.message_end_time]
    assert f"chunk at byte {chunk.chunk_start_offset} " in r.problem and "claims " in r.problem and r.lost_count == 6
