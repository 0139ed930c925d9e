"""scripts/demo's main job end to end on small demo bags: change_node process, play, record, report."""
from __future__ import annotations

import json
import os
import random
import re
import subprocess
import sys
from pathlib import Path

import pytest

from objcd_ros.data.synth_bag import BagConfig
from objcd_ros.demo.bags import ensure_demo_bags

pytestmark = pytest.mark.ros  # skipped when rclpy is missing: test/conftest.py


def test_demo_runs_the_node_and_reports_against_ground_truth(tmp_path):
    """The shipped model's own detector on a 10-frame drive at 384x192 (the model was trained
    at 512x256; at 192x96 it finds little). A queue of 20 keeps every frame however loaded
    the machine is, so the report is the same on every run: measured 2026-12-18 (three runs,
    identical) precision 17 %, recall 40 % of the 5 changed objects, 12 confirmed changes; with
    300 RPN proposals (issue 16, 18:29, one run) 32 % / 80 % with 19 confirmed.
    Flagging every matched pair CHANGED gave 13 % / 60 % with 23 confirmed: the cap on
    confirmed changes and the precision floor catch a demo that reports everything."""
    small = BagConfig(width=384, height=192, live_frames=10, keyframe_spacing=3.0, seed=1, detections=True)
    bags = ensure_demo_bags(tmp_path / "bags", small)  # the demo keeps bags that exist
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(1, 100)), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "objcd_ros.demo.demo", "--dir", str(tmp_path), "--rate", "0.5",
                        "--threads", "1", "--vote", "2/3", "--node-arg=-p", "--node-arg=queue_size:=20"],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout
    assert re.search(r"change_node \(the shipped default model[^\n]*, detections: model\)", out), out[-3000:]
    m = re.search(r"against the ground truth: precision (\d+) %, recall (\d+) % \((\d+) confirmed changes, "
                  r"(\d+) truly changed", out)
    assert m, out[-3000:]
    precision, recall, confirmed, truly = map(int, m.groups())
    assert truly == 5 and 3 <= confirmed <= 21 and precision >= 12 and recall >= 20, m.group(0)
    for line in ("output bag:", "change report:", "contact sheets:"):
        assert line in out
    # the object map of the same bags, its per-object figures beside the report's
    assert "object map (one status per physical object;" in out and "map, any change" in out
    assert "report, any change" in out and (tmp_path / "run" / "map.db").is_file()
    run = tmp_path / "run"
    from objcd_ros.report.changes import frames_from_bag, read_report

    frames, problem = frames_from_bag(run / "changes_bag")
    gt = json.loads(bags["ground_truth"].read_text())
    # every played frame is recorded (the queue of 20 holds them all, in order)
    recorded, played = [f.stamp_ns for f in frames], [f["stamp_ns"] for f in gt["frames"]]
    assert problem is None and recorded == played
    m = re.search(r"(\d+) drive frames played .*?, (\d+) received, (\d+) processed .*?, skipped (\d+)", out)
    assert m, out
    n_played, n_in, n_processed, n_skipped = map(int, m.groups())
    assert n_played == n_in == n_processed == len(recorded) == 10 and n_skipped == 0
    header, recs = read_report(run / "report.jsonl")
    assert header["k"] == 2 and header["n"] == 3 and len(recs) > 0
    assert (run / "sheets" / "contact_sheet.png").exists() == any(r["change"] for r in recs)

