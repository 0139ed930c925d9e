"""objcd play / objcd record over real rclpy + Fast DDS, checked with the independent mcap reader."""
from __future__ import annotations

import os
import random
import subprocess
import sys
import time

import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
from objcd_ros.bags.reader import BagReader

CFG = dict(width=96, height=48, live_frames=5, keyframe_spacing=3.0, seed=2)
DRIVE_TOPICS = ["/camera/image_raw", "/camera/camera_info", "/camera/pose"]


def _env():
    return dict(os.environ, ROS_DOMAIN_ID=str(random.randint(101, 200)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
                ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")


def _objcd(*args):
    return [sys.executable, "-m", "objcd_ros.cli", *args]


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    out = tmp_path_factory.mktemp("play") / "d"
    write_demo_bags(out, BagConfig(**CFG))
    return out


def _decode_all(bag_dir):
    """Every message of an MCAP bag decoded by mcap + mcap-ros2-support: [(topic, log_time, decoded, raw)]."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (f,) = list(bag_dir.glob("*.mcap"))
    out = []
    with open(f, "rb") as fh:
        for schema, channel, message, decoded in make_reader(
                fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.append((channel.topic, message.log_time, decoded, message.data))
    return out


def test_play_into_record(bags, tmp_path):
    env = _env()
    out = tmp_path / "rec"
    ready = tmp_path / "ready"
    rec = subprocess.Popen(_objcd("record", str(out), "--topics", *DRIVE_TOPICS, "/clock", "--idle", "3",
                                  "--ready-file", str(ready)), env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 60
        while not ready.exists() and time.monotonic() < end and rec.poll() is None:
            time.sleep(0.1)
        play = subprocess.run(_objcd("play", str(bags / "drive"), "--clock", "--rate", "2", "--wait", "20"),
                              env=env, capture_output=True, text=True, timeout=120)
        assert play.returncode == 0, play.stderr
        assert "played 15 messages" in play.stdout
        rout, rerr = rec.communicate(timeout=60)
    finally:
        if rec.poll() is None:
            rec.terminate()
            rec.wait(timeout=20)
    assert rec.returncode == 0, rerr
    got = _decode_all(out)
    src = list(BagReader(bags / "drive").messages())
    for topic in DRIVE_TOPICS:  # every message arrives once, unchanged (but DDS's 4-byte end padding), in order
        a = [bytes(raw) for t, _, _, raw in got if t == topic]
        b = [m.raw for m in src if m.topic == topic]
        assert len(a) == len(b) == 5
        for x, y in zip(a, b):
            assert x[:len(y)] == y and len(x) - len(y) < 4 and not any(x[len(y):])
    imgs = [d for t, _, d, _ in got if t == "/camera/image_raw"]
    assert [(d.width, d.height, d.encoding) for d in imgs] == [(96, 48, "bgr8")] * 5
    clock = [d.clock.sec * 10**9 + d.clock.nanosec for t, _, d, _ in got if t == "/clock"]
    assert clock == sorted(clock) and clock[0] >= src[0].timestamp and clock[-1] <= src[-1].timestamp
    assert len(clock) > len(src)  # ticks between the messages too


def test_keyframe_topics_are_latched(bags):
    """A subscriber that joins after play has finished still gets every keyframe; a volatile topic it does not."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, CameraInfo

    from objcd_ros.ros.rosio import play

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=random.randint(201, 230))
    try:
        node = rclpy.create_node("objcd_test_player", context=ctx)
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        st = play(node, bags / "map", rate=10.0, remap={"/map/camera/image_raw": "/keyframe/image",
                                                        "/map/camera/camera_info": "/late/camera_info"},
                  topics=["/map/camera/image_raw", "/map/camera/camera_info"], hold_s=0.0, spin=ex.spin_once)
        n = BagReader(bags / "map").topics["/map/camera/image_raw"].count
        assert n >= 3 and st.per_topic == {"/map/camera/image_raw": n, "/map/camera/camera_info": n}
        late = rclpy.create_node("objcd_test_late", context=ctx)
        ex.add_node(late)
        got = {"img": [], "info": []}
        latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        late.create_subscription(Image, "/keyframe/image", lambda m: got["img"].append(m), latched)
        late.create_subscription(CameraInfo, "/late/camera_info", lambda m: got["info"].append(m),
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        end = time.monotonic() + 20
        while len(got["img"]) < n and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
        for _ in range(10):
            ex.spin_once(timeout_sec=0.05)
        assert len(got["img"]) == n and got["info"] == []
        assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got["img"]] == sorted(
            m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got["img"])
        ex.shutdown()
    finally:
        rclpy.shutdown(context=ctx)


def test_play_errors_are_one_line(bags, tmp_path):
    env = _env()
    r = subprocess.run(_objcd("play", str(bags / "drive"), "--topics", "/nope"), env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1 and "no topic /nope" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(_objcd("play", str(tmp_path / "missing")), env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and "no such bag" in r.stderr and "Traceback" not in r.stderr
