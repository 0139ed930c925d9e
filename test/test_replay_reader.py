"""The replay bag reader on intact, truncated, index-less and corrupted bags (MCAP and sqlite3)."""
import shutil

import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
from objcd_ros.bags.reader import BagReader

CFG = dict(width=96, height=48, live_frames=6, keyframe_spacing=3.0, seed=1)


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def demo(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param) / "d"
    info = write_demo_bags(out, BagConfig(storage=request.param, **CFG))
    return out, info


def _read(path, topics=None):
    r = BagReader(path, topics)
    msgs = list(r.messages())
    r.close()
    return r, msgs


def test_intact_bag(demo):
    out, info = demo
    r, msgs = _read(out / "drive")
    assert r.problem is None and len(msgs) == info["drive_messages"] == r.read_count
    assert {t: i.count for t, i in r.topics.items()} == {
        "/camera/image_raw": 6, "/camera/camera_info": 6, "/camera/pose": 6}
    assert [m.timestamp for m in msgs] == sorted(m.timestamp for m in msgs)
    img = r.deserialize(next(m for m in msgs if m.topic == "/camera/image_raw"))
    assert (img.width, img.height, img.encoding) == (96, 48, "bgr8")
    r2, only = _read(out / "drive", ["/camera/pose"])
    assert len(only) == 6 and {m.msgtype for m in only} == {"geometry_msgs/msg/PoseStamped"}


def _storage(path):
    return next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))


def test_truncated_mcap_is_read_up_to_the_damage(tmp_path):
    info = write_demo_bags(tmp_path / "d", BagConfig(storage="mcap", **CFG))
    full = _read(tmp_path / "d" / "drive")[1]
    f = _storage(tmp_path / "d" / "drive")
    f.write_bytes(f.read_bytes()[: f.stat().st_size * 6 // 10])
    r, msgs = _read(tmp_path / "d" / "drive")
    assert r.problem and str(f) in r.problem and "\n" not in r.problem and "the rest is lost" in r.problem
    assert 0 < len(msgs) < info["drive_messages"]
    assert [(m.topic, m.timestamp, m.raw) for m in msgs] == [(m.topic, m.timestamp, m.raw) for m in full[:len(msgs)]]
    assert r.deserialize(next(m for m in msgs if m.topic == "/camera/image_raw")).width == 96


def test_missing_metadata_reads_the_storage_file(tmp_path):
    write_demo_bags(tmp_path / "d", BagConfig(storage="mcap", **CFG))
    (tmp_path / "d" / "drive" / "metadata.yaml").unlink()
    r, msgs = _read(tmp_path / "d" / "drive")
    assert len(msgs) == 18 and "metadata.yaml: missing" in r.problem


def test_unreadable_bags_give_one_clear_line(tmp_path):
    write_demo_bags(tmp_path / "d", BagConfig(storage="sqlite3", **CFG))
    f = _storage(tmp_path / "d" / "drive")
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(ValueError, match=rf"{f}: unreadable bag \("):
        BagReader(tmp_path / "d" / "drive")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    r, msgs = _read(junk)
    assert msgs == [] and str(junk) in r.problem
    shutil.rmtree(tmp_path / "d")
    with pytest.raises(FileNotFoundError):
        BagReader(tmp_path / "d" / "drive")
