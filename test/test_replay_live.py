"""Live: `objcd play` into a running change_node process; `objcd record` collects its outputs; per
frame they match the offline replay of the same bags (same detections, matches and statuses)."""
from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
from objcd_ros.replay.offline import ReplayOptions, replay
from objcd_ros.report.changes import frames_from_bag

BIN = Path(sys.executable).parent
CFG = dict(width=192, height=96, live_frames=8, keyframe_spacing=3.0, seed=6, detections=True)
PARAMS = {"detection_source": "external", "map_detections_topic": "/map/camera/detections", "gamma": 0.0,
          "method": "enn", "threads": 1, "input_reliability": "reliable", "input_depth": 50, "queue_size": 50,
          "publish_debug_image": False}
TOPICS = ["/detections", "/keyframe_detections", "/changes", "/change_mask", "/keyframe_change_mask", "/label_info"]


def _tool(name, module):
    exe = BIN / name
    return [str(exe)] if exe.exists() else [sys.executable, "-m", module]


def _ros_value(v):
    return str(v).lower() if isinstance(v, bool) else str(v)


def _entries(frames):
    return {f.stamp_ns: (f.map_keyframe_id, f.keyframe_stamp_ns,
                         [(c.status, c.live_index, c.keyframe_index, c.map_object_id, c.live_class,
                           [round(v, 2) for v in (c.live_box or [])], [round(v, 2) for v in (c.keyframe_box or [])])
                          for c in f.changes]) for f in frames}


def test_live_node_matches_offline_replay(tmp_path):
    info = write_demo_bags(tmp_path / "bags", BagConfig(**CFG))
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(1, 100)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1")
    rec_bag = tmp_path / "live"
    ready = tmp_path / "ready"
    rec = subprocess.Popen(_tool("objcd", "objcd_ros.cli") + [
        "record", str(rec_bag), "--topics", *TOPICS, "--idle", "6", "--idle-topics", "/changes", "--duration", "240",
        "--subscribed-file", str(ready)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node_cmd = _tool("change_node", "objcd_ros.ros.change_node") + ["--ros-args", "-p", f"map_bag:={info['map']}"]
    for k, v in PARAMS.items():
        node_cmd += ["-p", f"{k}:={_ros_value(v)}"]
    node_cmd += ["-r", "image:=/camera/image_raw", "-r", "camera_info:=/camera/camera_info", "-r",
                 "pose:=/camera/pose", "-r", "external_detections:=/camera/detections"]
    node = subprocess.Popen(node_cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 180  # the recorder must hear every node output before the first frame goes in
        while not ready.exists() and time.monotonic() < end and node.poll() is None:
            time.sleep(0.1)
        assert ready.exists(), "the recorder never subscribed to all node outputs"
        play = subprocess.run(_tool("objcd", "objcd_ros.cli") + [
            "play", info["drive"], "--wait", "150", "--rate", "0.5"], env=env, capture_output=True, text=True,
            timeout=300)
        assert play.returncode == 0, play.stderr
        rout, _ = rec.communicate(timeout=120)
        assert rec.returncode == 0, rout
    finally:
        for p in (rec, node):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
    node_out = node.stdout.read() if node.stdout else ""
    live, problem = frames_from_bag(rec_bag)
    assert problem is None
    import torch

    torch.set_num_threads(1)
    summ = replay(ReplayOptions(drive=info["drive"], map=info["map"], out=str(tmp_path / "offline"),
                                detections_topic="/camera/detections", overrides=dict(PARAMS)), progress=False)
    offline, _ = frames_from_bag(tmp_path / "offline")
    assert summ.processed == len(offline) == CFG["live_frames"]
    # reliable input and a deep queue: the node processed every frame, each exactly once
    assert len(live) == len(offline), node_out[-2000:]
    a, b = _entries(live), _entries(offline)
    assert set(a) == set(b)
    for ns in sorted(b):
        assert a[ns] == b[ns], f"frame {ns}"
    statuses = {c[0] for _, _, ch in b.values() for c in ch}
    assert len(statuses) >= 2  # a real mix of decisions was compared, not only one status
    gt = json.loads(Path(info["sidecar"]).read_text())
    assert sorted(b) == [f["stamp_ns"] for f in gt["frames"]]
