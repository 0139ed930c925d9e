"""synth-bag: written with rosbags, read back with rosbags and with the independent mcap reader."""
import json

import numpy as np
import pytest

from objcd_ros.cli import main
from objcd_ros.data.synth_bag import LIVE_PERIOD_NS, BagConfig, write_demo_bag

CFG = dict(width=128, height=64, live_frames=4, keyframe_spacing=2.0, speed=6.0, seed=3)
TOPICS = {"/map/camera/image_raw": "sensor_msgs/msg/Image", "/map/camera/camera_info": "sensor_msgs/msg/CameraInfo",
          "/map/camera/pose": "geometry_msgs/msg/PoseStamped", "/camera/image_raw": "sensor_msgs/msg/Image",
          "/camera/camera_info": "sensor_msgs/msg/CameraInfo", "/camera/pose": "geometry_msgs/msg/PoseStamped"}


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def bag(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param) / "drive"
    info = write_demo_bag(out, BagConfig(storage=request.param, **CFG))
    return out, info, json.loads(open(info["sidecar"]).read())


def _read_rosbags(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    msgs = []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        for conn, t, raw in reader.messages():
            msgs.append((conn.topic, t, reader.deserialize(raw, conn.msgtype)))
    return msgs


def _stamp_ns(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def test_rosbags_round_trip(bag):
    path, info, gt = bag
    msgs = _read_rosbags(path)
    assert len(msgs) == info["messages"] == 3 * (info["keyframes"] + info["live_frames"])
    by_topic = {}
    for topic, t, m in msgs:
        by_topic.setdefault(topic, []).append((t, m))
        assert _stamp_ns(m) == t  # header stamp == bag time
    imgs = by_topic["/camera/image_raw"]
    assert [_stamp_ns(m) for _, m in imgs] == [f["stamp_ns"] for f in gt["frames"]]
    assert np.all(np.diff([t for t, _ in imgs]) == LIVE_PERIOD_NS)  # 10 Hz
    assert max(t for t, _ in by_topic["/map/camera/image_raw"]) < min(t for t, _ in imgs)  # map run earlier
    for topic, frame in (("/camera/image_raw", "camera_optical_frame"),
                         ("/map/camera/image_raw", "map_camera_optical_frame")):
        for _, m in by_topic[topic]:
            assert m.encoding == "bgr8" and (m.width, m.height, m.step) == (128, 64, 384)
            assert m.header.frame_id == frame and len(m.data) == 128 * 64 * 3
    for _, m in by_topic["/camera/camera_info"]:
        np.testing.assert_allclose(m.k.reshape(3, 3), gt["K"])
    # poses: T_map_cam in frame "map", equal to the sidecar's
    for (_, m), f in zip(by_topic["/camera/pose"], gt["frames"]):
        from scipy.spatial.transform import Rotation

        q = m.pose.orientation
        R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        T = np.array(f["T_map_cam"])
        assert m.header.frame_id == "map"
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)
        np.testing.assert_allclose([m.pose.position.x, m.pose.position.y, m.pose.position.z], T[:3, 3], atol=1e-6)
        assert R[2, 2] < 0.5 and R[:, 2] @ [1, 0, 0] > 0.8  # optical z looks along the street (+x)


def test_sidecar_names_keyframes_and_changes(bag):
    path, info, gt = bag
    key_stamps = {k["stamp_ns"] for k in gt["keyframes"]}
    statuses = set()
    for f in gt["frames"]:
        assert f["keyframe_stamp_ns"] in key_stamps
        for o in f["objects"]:
            statuses.add(o["status"])
            assert o["status"] in gt["statuses"]
            assert o["box_live"] is not None or o["box_keyframe"] is not None
            if o["status"] == "APPEARED":
                assert o["box_keyframe"] is None and o["category_keyframe"] is None
            if o["status"] == "DISAPPEARED":
                assert o["box_live"] is None and o["category_live"] is None
            assert o["matched"] == (o["box_live"] is not None and o["box_keyframe"] is not None)
    assert "UNCHANGED" in statuses and len(statuses) >= 2


def test_independent_mcap_reader(tmp_path_factory):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = tmp_path_factory.mktemp("mcap2") / "drive"
    info = write_demo_bag(out, BagConfig(storage="mcap", **CFG))
    files = list(out.glob("*.mcap"))
    assert len(files) == 1
    seen = {}
    with open(files[0], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.name == TOPICS[channel.topic]
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            assert decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec == message.log_time
            if schema.name == "sensor_msgs/msg/Image":
                img = np.frombuffer(bytes(decoded.data), np.uint8).reshape(decoded.height, decoded.width, 3)
                assert img.std() > 5  # a rendered street, not a blank frame
    assert seen["/camera/image_raw"] == info["live_frames"] and seen["/map/camera/pose"] == info["keyframes"]


def test_split_bags_with_bad_frames(tmp_path):
    """DIR/map holds only keyframes, DIR/drive only live frames (no day-long gap), bad frames listed apart."""
    from objcd_ros.data.synth_bag import BAD_KINDS, write_demo_bags

    info = write_demo_bags(tmp_path / "d", BagConfig(storage="mcap", bad_frames=True, **CFG))
    gt = json.loads(open(info["sidecar"]).read())
    assert info["sidecar"] == str(tmp_path / "d" / "ground_truth.json")
    maps = _read_rosbags_any(tmp_path / "d" / "map")
    drive = _read_rosbags_any(tmp_path / "d" / "drive")
    assert {t for t, _, _ in maps} == {k for k in TOPICS if k.startswith("/map/")}
    assert {t for t, _, _ in drive} == {k for k in TOPICS if not k.startswith("/map/")}
    assert len(maps) == 3 * info["keyframes"] and len(drive) == 3 * (info["live_frames"] + len(BAD_KINDS))
    times = [t for _, t, _ in drive]
    assert times == sorted(times) and max(times) - min(times) < 10**9  # a 0.3 s drive, no gap
    assert sorted(b["kind"] for b in gt["bad_frames"]) == sorted(BAD_KINDS)
    good = {f["stamp_ns"] for f in gt["frames"]}
    imgs = {_stamp_ns(m): m for t, _, m in drive if t == "/camera/image_raw"}
    assert set(imgs) == good | {b["stamp_ns"] for b in gt["bad_frames"]} and not good & {b["stamp_ns"] for b in gt["bad_frames"]}
    for b in gt["bad_frames"]:
        m = imgs[b["stamp_ns"]]
        if b["kind"] == "unknown_encoding":
            assert m.encoding == "yuv422_yuy2" and len(m.data) == m.step * m.height
        elif b["kind"] == "truncated_data":
            assert m.encoding == "bgr8" and len(m.data) < m.step * m.height
    # every keyframe lists its own objects with boxes, keyed by the same instance ids as the frames
    ids = {o["id"] for k in gt["keyframes"] for o in k["objects"]}
    assert ids and ids >= {o["id"] for f in gt["frames"] for o in f["objects"] if o["box_keyframe"] is not None}


def _read_rosbags_any(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]


def test_typestore_has_our_messages():
    from objcd_ros.bags.typestore import typestore

    ts = typestore()
    assert {"objcd_msgs/msg/ObjectChangeArray", "vision_msgs/msg/Detection2DArray"} <= set(ts.types)


def test_cli_synth_bag(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["synth-bag", "--out", str(out), "--size", "96x48", "--live-frames", "2",
                 "--storage", "sqlite3", "--single"]) == 0
    assert "live frames" in capsys.readouterr().out
    assert list(out.glob("*.db3")) and (tmp_path / "b.gt.json").exists()
    assert main(["synth-bag", "--out", str(out), "--single"]) == 1
    err = capsys.readouterr().err
    assert "exists already" in err and "Traceback" not in err
    assert main(["synth-bag", "--out", str(tmp_path / "s"), "--size", "96x48", "--live-frames", "2"]) == 0
    assert list((tmp_path / "s" / "map").glob("*.mcap")) and list((tmp_path / "s" / "drive").glob("*.mcap"))
    assert (tmp_path / "s" / "ground_truth.json").exists()
    assert main(["synth-bag", "--out", str(tmp_path / "s")]) == 1
    assert "exists already" in capsys.readouterr().err
