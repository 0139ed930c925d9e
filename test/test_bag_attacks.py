"""Issue 17 items 3, 6, 10, 14: bags that lie (a chunk bomb, a damaged record length, channels missing
from the summary, rosbag2's own test bags), the map-bag loader on a truncated bag, and ``objcd play``
refusing types it does not know."""
from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from attacks import T0, corrupt_record_length, drive_bag, zstd_chunk_bomb
from objcd_ros.bags.reader import BagMessage, BagReader, LostMessage

HERE = Path(__file__).parent
PEER = HERE / "data" / "peer-bags"
ROOT = HERE.parent


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(HERE)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def _read(path, **kw):
    r = BagReader(path, **kw)
    msgs = list(r.messages(lost=True))
    r.close()
    return r, msgs


# ---------------------------------------------------------------- item 3: chunk bomb
@pytest.fixture(scope="module")
def bomb(tmp_path_factory):
    return zstd_chunk_bomb(tmp_path_factory.mktemp("bomb") / "bomb.mcap")


def test_a_zstd_chunk_declaring_a_1_gib_message_is_a_bad_chunk_never_decompressed(bomb):
    assert bomb.stat().st_size < 40_000
    r, msgs = _read(bomb)
    assert r.read_count == 0 and r.lost_count == 1 and len(r.bad_chunks) == 1
    (lost,) = msgs
    assert isinstance(lost, LostMessage) and lost.topic == "/camera/image_raw" and lost.timestamp == T0
    assert "more than max_chunk_bytes 67108864" in r.problem and str(bomb) in r.problem
    # the independent mcap reader sees the same single chunk (the bag is well formed, only huge)
    from mcap.reader import make_reader

    with open(bomb, "rb") as fh:
        (ci,) = make_reader(fh).get_summary().chunk_indexes
    assert ci.uncompressed_size > 1 << 30


def test_the_chunk_bomb_costs_bounded_memory_in_a_subprocess(bomb):
    # VmHWM (this process image's peak RSS): ru_maxrss would include the forking pytest process's
    code = ("import re, sys; from objcd_ros.bags.reader import BagReader; "
            "r = BagReader(sys.argv[1]); n = sum(1 for _ in r.messages(lost=True)); "
            "print(n, re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1))")
    out = subprocess.run([sys.executable, "-c", code, str(bomb)], capture_output=True, text=True, env=_env(),
                         timeout=120)
    assert out.returncode == 0, out.stderr
    n, rss_kb = map(int, out.stdout.split())
    assert n == 1 and rss_kb < 400_000  # over 1 GiB when decompressed


def test_max_chunk_bytes_raises_the_cap(tmp_path):
    path = tmp_path / "drive"
    drive_bag(path, 6, size=(200, 150))  # 90 kB images: one chunk of about 540 kB
    r, msgs = _read(path, max_chunk_bytes=1 << 16)
    assert r.read_count == 0 and r.lost_count == 6 and "max_chunk_bytes 65536" in r.problem
    r, msgs = _read(path, max_chunk_bytes=1 << 20)
    assert r.read_count == 6 and r.problem is None


# ---------------------------------------------------------------- item 6: a damaged record length
@pytest.mark.parametrize("delta", [7, -5, 1 << 40])
def test_a_corrupted_record_length_loses_only_that_message(tmp_path, delta):
    path = tmp_path / "drive"
    drive_bag(path, 20)
    _r, before = _read(path)
    (f,) = path.glob("*.mcap")
    corrupt_record_length(f, 7, delta)
    r, after = _read(path)
    got = [m for m in after if isinstance(m, BagMessage)]
    lost = [m for m in after if isinstance(m, LostMessage)]
    assert len(got) + len(lost) == 20 and len(lost) == 1 and lost[0].timestamp == before[7].timestamp
    assert [(m.timestamp, m.raw) for m in got] == [(m.timestamp, m.raw) for m in before if m is not before[7]]
    assert "damaged record" in r.problem and "19 of the 20 messages its index lists were recovered" in r.problem


# ---------------------------------------------------------------- item 6: mcap Writer sweep
def _ros_messages():
    from objcd_ros.data.synth_bag import _Msgs

    m = _Msgs()
    out = []
    for i in range(24):
        ns = T0 + i * 10_000_000
        img = np.full((6, 8, 3), i, np.uint8)
        out.append(("/camera/image_raw", "sensor_msgs/msg/Image", ns, bytes(m.image(ns, "cam", img))))
        out.append(("/camera/pose", "geometry_msgs/msg/PoseStamped", ns + 1, bytes(m.pose(ns + 1, np.eye(4)))))
    return out, m.ts


SWEEP = list(itertools.product(("none", "zstd"), (True, False), ("all", "none"), (True, False), (True, False),
                               (True, False), (256, 1 << 20)))


def test_the_sweep_has_128_writer_option_combinations():
    assert len(SWEEP) == 128


@pytest.mark.parametrize("comp,chunking,index,stats,offsets,repeat,chunk_size", SWEEP)
def test_every_mcap_writer_variant_reads_back_exactly(tmp_path, comp, chunking, index, stats, offsets, repeat,
                                                     chunk_size):
    from mcap.writer import CompressionType, IndexType, Writer

    msgs, ts = _ros_messages()
    f = tmp_path / "w.mcap"
    with open(f, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD if comp == "zstd" else
                   CompressionType.NONE, index_types=IndexType.ALL if index == "all" else IndexType.NONE,
                   repeat_channels=repeat, repeat_schemas=repeat, use_chunking=chunking, use_statistics=stats,
                   use_summary_offsets=offsets)
        w.start(profile="ros2", library="sweep")
        ids = {}
        for topic, msgtype, _ns, _raw in msgs:
            if topic not in ids:
                sid = w.register_schema(msgtype, "ros2msg", b"")
                ids[topic] = w.register_channel(topic, "cdr", sid)
        for topic, _t, ns, raw in msgs:
            w.add_message(ids[topic], log_time=ns, data=raw, publish_time=ns)
        w.finish()
    r, got = _read(f)
    assert r.problem is None, r.problem
    key = lambda m: (m.topic, m.timestamp, m.raw)  # noqa: E731
    assert sorted(map(key, got)) == sorted((t, ns, bytes(raw)) for t, _m, ns, raw in msgs)
    assert {t: i.msgtype for t, i in r.topics.items()} == {"/camera/image_raw": "sensor_msgs/msg/Image",
                                                          "/camera/pose": "geometry_msgs/msg/PoseStamped"}


# ---------------------------------------------------------------- item 6: rosbag2's own test bags
@pytest.mark.parametrize("name,counts", [("rosbag2-mcap-talker", {"/topic": 10, "/rosout": 10}),
                                         ("rosbag2-mcap-convert_a", {"a_empty": 100, "b_basictypes": 50})])
def test_rosbag2_test_bags_read_every_message_as_a_folder_and_as_a_file(name, counts):
    import yaml
    from mcap.reader import make_reader

    folder = PEER / name
    meta = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    declared = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]
                if t["message_count"]}
    assert declared == counts
    (f,) = folder.glob("*.mcap")
    with open(f, "rb") as fh:
        ref = sorted((c.topic, m.log_time, bytes(m.data)) for _, c, m in make_reader(fh).iter_messages())
    for path in (folder, f):
        r, got = _read(path)
        assert r.problem is None, r.problem
        assert sorted((m.topic, m.timestamp, m.raw) for m in got) == ref
        n = {t: sum(1 for m in got if m.topic == t) for t in counts}
        assert n == counts and r.read_count == sum(counts.values())
    r, _ = _read(folder)
    assert any("rosbags read fewer messages than the bag declares" in n and "all found" in n for n in r.notes)
    for m in got:
        if m.msgtype in r.typestore.types:  # (convert_a's test_msgs carry no definitions)
            r.deserialize(m)  # the recovered messages decode with their real types


# ---------------------------------------------------------------- item 10: the node's map-bag loader
def test_the_map_bag_loader_reads_a_truncated_bag_as_far_as_it_can(tmp_path):
    from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
    from objcd_ros.pipeline.frame import Frame
    from objcd_ros.pipeline.map_bag import read_keyframes

    info = write_demo_bags(tmp_path / "demo", BagConfig(width=96, height=64, live_frames=12, seed=1,
                                                                  keyframe_spacing=1.0))
    (f,) = Path(info["map"]).glob("*.mcap")
    full = list(read_keyframes(info["map"], "/map/camera/image_raw", "/map/camera/camera_info", "/map/camera/pose"))
    assert len(full) == info["keyframes"] >= 3 and all(isinstance(k, Frame) for k in full)  # a Frame or a Skip each
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    problems: list = []
    half = list(read_keyframes(info["map"], "/map/camera/image_raw", "/map/camera/camera_info", "/map/camera/pose",
                               problems=problems))
    frames = [k for k in half if isinstance(k, Frame)]
    assert 0 < len(frames) < len(full) and problems and str(f) in problems[-1]
    for fr in frames:  # what was read is what was written
        (same,) = [g for g in full if g.stamp_ns == fr.stamp_ns]
        assert np.array_equal(same.image, fr.image) and np.allclose(same.K, fr.K)


# ---------------------------------------------------------------- item 14: play resolves known types only
def test_play_refuses_a_type_it_does_not_know_and_imports_nothing(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_types_from_msg

    from objcd_ros.bags.typestore import typestore

    pkg = tmp_path / "site" / "evilpkg" / "msg"
    pkg.mkdir(parents=True)
    (pkg.parent / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text(f"open({str(tmp_path / 'imported')!r}, 'w').write('x')\nclass Boom: pass\n")
    ts = typestore()
    ts.register(get_types_from_msg("string data", "evilpkg/msg/Boom"))
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/boom", "evilpkg/msg/Boom", typestore=ts)
        w.write(c, T0, ts.serialize_cdr(ts.types["evilpkg/msg/Boom"](data="x"), "evilpkg/msg/Boom"))
    env = _env()
    env["PYTHONPATH"] = str(tmp_path / "site") + os.pathsep + env["PYTHONPATH"]
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(100 + os.getpid() % 100)
    out = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "play", str(bag), "--hold", "0"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "/boom" in lines[0] and "'evilpkg/msg/Boom' is not a known" in lines[0]
    assert not (tmp_path / "imported").exists()
