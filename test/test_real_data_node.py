"""Bring your own detector, and a debug view that arrives: three processes over Fast DDS with
its DEFAULT settings (no project profile file anywhere).

- yolo_peer.py (its own process): a COCO-80 detector stand-in publishing Detection2DArray with
  COCO class ids ("2", "0", "11", "4") and names ("car") beside its camera image;
- change_node (its own process): detection_source external, class_map
  config/class_map_yolo_coco.yaml;
- this test's node, an independent subscriber: our categories on detections / changes, the
  unmapped class counted in diagnostics, and debug_image/compressed decoded as a JPEG.

With method nn, gamma 0 and the same image as keyframe and live frame, identical boxes have
identical features, so their statuses are deterministic even with an untrained model
(test_change_node.py explains why).
"""
from __future__ import annotations

import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
import rclpy.executors  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BIN = Path(sys.executable).parent
PROFILE_VARS = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE")
ENV = {k: v for k, v in os.environ.items() if k not in PROFILE_VARS}
ENV.update(ROS_DOMAIN_ID=str(random.randint(201, 230)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
           ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1",
           PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
START = 6000
UNCHANGED = 1


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CompressedImage
    from vision_msgs.msg import Detection2DArray

    from objcd_msgs.msg import ObjectChangeArray

    tmp = tmp_path_factory.mktemp("byod")
    saved = {k: os.environ.pop(k, None) for k in PROFILE_VARS}  # this process too: DDS defaults
    log_node, log_peer = open(tmp / "node.log", "w"), open(tmp / "peer.log", "w")
    node = subprocess.Popen(
        [str(BIN / "change_node"), "--ros-args", "-r", "__ns:=/y", "-p", "detection_source:=external",
         "-p", f"class_map:={ROOT / 'config' / 'class_map_yolo_coco.yaml'}", "-p", "method:=nn", "-p", "gamma:=0.0",
         "-p", "use_camera_info:=false", "-p", "use_pose:=false", "-p", "threads:=1", "-p", "sync_timeout_s:=5.0",
         "-p", "debug_jpeg_quality:=80"], env=ENV, stdout=log_node, stderr=subprocess.STDOUT, text=True)
    peer = subprocess.Popen([sys.executable, str(HERE / "yolo_peer.py"), "/y", str(START)], env=ENV,
                            stdout=log_peer, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ENV["ROS_DOMAIN_ID"]))
    me = rclpy.create_node("independent_viewer", context=ctx)
    got: dict = {}
    lock = threading.Lock()

    def cb(name):
        def f(msg):
            with lock:
                got.setdefault(name, []).append(msg)
        return f
    for name, typ in (("detections", Detection2DArray), ("keyframe_detections", Detection2DArray),
                      ("changes", ObjectChangeArray), ("debug_image/compressed", CompressedImage)):
        me.create_subscription(typ, f"/y/{name}", cb(name), 10)  # rclpy's default QoS: reliable, depth 10
    me.create_subscription(DiagnosticArray, "/diagnostics", cb("diagnostics"), 10)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(me)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    yield got, lock, node, tmp
    ex.shutdown()
    me.destroy_node()
    rclpy.try_shutdown(context=ctx)
    for p in (peer, node):
        p.send_signal(2)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    log_node.close()
    log_peer.close()
    for k, v in saved.items():
        if v is not None:
            os.environ[k] = v


def _wait(pred, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r = pred()
        if r:
            return r
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _stamp(m) -> int:
    return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec


def _names(arr) -> list:
    return [d.results[0].hypothesis.class_id for d in arr.detections]


def test_external_detector_through_class_map_and_compressed_debug_view(system):
    got, lock, node, tmp = system

    def complete():  # a stamp with every output, the JPEG debug view included
        with lock:
            by = {n: {_stamp(m): m for m in got.get(n, [])} for n in
                  ("detections", "keyframe_detections", "changes", "debug_image/compressed")}
        common = set.intersection(*(set(v) for v in by.values()))
        return {n: v[min(common)] for n, v in by.items()} if common else None
    try:
        out = _wait(complete, 150, "all outputs of one live frame, debug_image/compressed included")
    finally:
        if node.poll() is not None:
            print((tmp / "node.log").read_text()[-3000:])
    assert _names(out["detections"]) == ["car", "pedestrian", "bench"]  # "4" (airplane) dropped
    assert _names(out["keyframe_detections"]) == ["car", "pedestrian", "traffic_sign"]
    st = {(c.live_index, c.keyframe_index): c.status for c in out["changes"].changes}
    assert st[(0, 0)] == UNCHANGED and st[(1, 1)] == UNCHANGED
    assert {c.live.results[0].hypothesis.class_id for c in out["changes"].changes if c.live_index >= 0} <= {
        "car", "pedestrian", "bench"}
    jpg = out["debug_image/compressed"]
    assert jpg.format == "jpeg" and _stamp(jpg) == _stamp(out["changes"])
    img = cv2.imdecode(np.frombuffer(bytes(jpg.data), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] == 2 * 640 and img.shape[0] > 360
    assert len(jpg.data) < 640 * 360 * 3 * 2 / 4  # well under the 1.4 MB of the rgb8 view
    # the keyframe's and every live frame's airplane counted, nothing else unmapped
    def diag():
        with lock:
            for arr in reversed(got.get("diagnostics", [])):
                for s in arr.status:
                    if s.hardware_id == "/y/change_node":
                        kv = {v.key: v.value for v in s.values}
                        if int(kv["frames_out"]) >= 1:
                            return kv
        return None
    kv = _wait(diag, 30, "diagnostics of /y/change_node")
    assert int(kv["unmapped_class_detections"]) >= 1 + int(kv["frames_out"])
    assert int(kv["unknown_class_detections"]) == 0  # every mapped name is a model class
    print(f"debug_image/compressed: {len(jpg.data)} bytes for {img.shape[1]}x{img.shape[0]}")
