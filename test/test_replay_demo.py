"""scripts/demo's main job end to end on small demo bags: change_node process, play, record, report."""
from __future__ import annotations

import json
import os
import random
import re
import subprocess
import sys
from pathlib import Path

from objcd_ros.data.synth_bag import BagConfig
from objcd_ros.demo.bags import ensure_demo_bags


def test_demo_runs_the_node_and_reports_against_ground_truth(tmp_path):
    small = BagConfig(width=192, height=96, live_frames=10, keyframe_spacing=3.0, seed=1, detections=True)
    bags = ensure_demo_bags(tmp_path / "bags", small)  # the demo keeps bags that exist
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(1, 100)), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "objcd_ros.demo.demo", "--dir", str(tmp_path), "--rate", "0.5",
                        "--threads", "1", "--vote", "2/3"], env=env, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout
    assert "against the ground truth: precision" in out and "recall" in out
    for line in ("output bag:", "change report:", "contact sheets:"):
        assert line in out
    run = tmp_path / "run"
    from objcd_ros.report.changes import frames_from_bag, read_report

    frames, problem = frames_from_bag(run / "changes_bag")
    gt = json.loads(bags["ground_truth"].read_text())
    # every played frame is recorded or counted as a skip (latest-frame-wins may drop one on a loaded machine)
    recorded, played = [f.stamp_ns for f in frames], [f["stamp_ns"] for f in gt["frames"]]
    assert problem is None and recorded == [t for t in played if t in set(recorded)] and len(recorded) >= 8
    m = re.search(r"(\d+) drive frames played .*?, (\d+) received, (\d+) processed .*?, skipped (\d+)", out)
    assert m, out
    n_played, n_in, n_processed, n_skipped = map(int, m.groups())
    assert n_played == n_in == 10 and n_processed == len(recorded) and n_processed + n_skipped == n_in
    header, recs = read_report(run / "report.jsonl")
    assert header["k"] == 2 and header["n"] == 3 and len(recs) > 0
    assert (run / "sheets" / "contact_sheet.png").exists() == any(r["change"] for r in recs)

