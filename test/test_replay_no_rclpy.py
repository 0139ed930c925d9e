"""`objcd replay` runs a whole drive with rclpy and every ROS message package unimportable
(a meta-path blocker in the subprocess), and its output bag decodes with rclpy equal to
the messages the node's own rclpy path builds for the same frames."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags

CFG = dict(width=192, height=96, live_frames=5, keyframe_spacing=3.0, seed=8, detections=True)
SET = {"detection_source": "external", "map_detections_topic": "/map/camera/detections", "method": "enn"}
BLOCKED = ("rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "sensor_msgs", "geometry_msgs",
           "vision_msgs", "objcd_msgs", "diagnostic_msgs", "rosidl_runtime_py", "rosidl_parser")
BLOCKER = f"""
import sys

class NoRos:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {BLOCKED!r}:
            raise ImportError(f"{{name}} is blocked: offline replay must not need it")
        return None

sys.meta_path.insert(0, NoRos())
try:
    import rclpy  # noqa: F401
    sys.exit("the blocker does not work")
except ImportError:
    pass
from objcd_ros.cli import main
code = main(sys.argv[1:])
leaked = sorted(m for m in sys.modules if m.split(".")[0] in {BLOCKED!r})
sys.exit(f"imported {{leaked}}" if leaked else code)
"""


def _expected(drive: Path, mapb: Path):
    """The node's rclpy path over the same bags: the per-frame messages (rclpy objects) and the
    pipeline's effective settings."""
    import torch

    from objcd_ros.pipeline import ChangePipeline, load_model
    from objcd_ros.pipeline import params as P
    from objcd_ros.pipeline.map_bag import read_keyframes
    from objcd_ros.ros import convert as cv

    torch.set_num_threads(1)
    values = {**P.defaults(), **SET}
    pipe = ChangePipeline(load_model(warn=lambda s: None).model, P.pipeline_config(values))
    pipe.set_thresholds(**P.threshold_kwargs(values))
    tol = int(values["sync_tolerance_s"] * 1e9)
    for f in read_keyframes(str(mapb), "/map/camera/image_raw", "/map/camera/camera_info", "/map/camera/pose",
                            "/map/camera/detections", tol):
        assert pipe.add_keyframe(f).ok
    out = {}
    for f in read_keyframes(str(drive), "/camera/image_raw", "/camera/camera_info", "/camera/pose",
                            "/camera/detections", tol):
        res = pipe.process(f)
        assert res.ok
        out[f.stamp_ns] = cv.result_msgs(res, f.image, pipe.store.get(res.keyframe.keyframe_id).frame.image,
                                         change_probability=cv.scores_are_probabilities(pipe.model))
    return out, pipe.settings


def test_replay_runs_without_rclpy_and_decodes_equal_to_the_rclpy_path(tmp_path):
    pytest.importorskip("rclpy")  # for the comparison in this process
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader

    from objcd_ros.ros.rosio import msg_class

    info = write_demo_bags(tmp_path / "bags", BagConfig(**CFG))
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", BLOCKER, "replay", info["drive"], "--map", info["map"], "-o", str(out),
           "--detections-topic", "/camera/detections", "--no-progress", "--summary-json", str(tmp_path / "s.json"),
           "--set", *[f"{k}={v}" for k, v in SET.items()]]
    r = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    summ = json.loads((tmp_path / "s.json").read_text())
    assert summ["processed"] == summ["frames_read"] == CFG["live_frames"] and not summ["problems"]

    expected, settings = _expected(Path(info["drive"]), Path(info["map"]))
    seen = {}
    with Reader(out) as reader:
        for conn, t, raw in reader.messages():
            msg = deserialize_message(raw, msg_class(conn.msgtype))
            if conn.topic == "/label_info":  # the effective threshold, never the -1 sentinel
                assert msg.threshold == pytest.approx(settings.score_threshold) and msg.threshold >= 0
                continue
            assert msg == expected[t][conn.topic.lstrip("/")], (conn.topic, t)
            seen[(t, conn.topic)] = True
    assert len(seen) == sum(len(m) for m in expected.values()) == 6 * CFG["live_frames"]
