"""``objcd map`` end to end on a small synthetic street (real bags, the shipped model, external
ground-truth boxes): build, update, the same drive again, show / history / export, and bad input
(a map bag without poses, a drive far from every landmark)."""
from __future__ import annotations

import hashlib
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from objcd_ros.bags.typestore import typestore
from objcd_ros.data.synth_bag import BagConfig, write_demo_bags

EXT_MAP = ["--set", "detection_source=external", "--detections-topic", "/map/camera/detections"]
EXT_DRIVE = ["--set", "detection_source=external", "--detections-topic", "/camera/detections"]


def _cli(*argv: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "objcd_ros.cli", "map", *argv, "--no-progress"]
                          if argv[0] in ("build", "update") else [sys.executable, "-m", "objcd_ros.cli", "map", *argv],
                          capture_output=True, text=True, timeout=timeout, env={**__import__("os").environ,
                                                                                 "OMP_NUM_THREADS": "1"})


def _digest(db: Path) -> str:
    con = sqlite3.connect(db)
    h = hashlib.sha256()
    for t in ("drives", "landmarks", "observations", "evidence", "events", "landmark_rtree"):
        for row in con.execute(f"SELECT * FROM {t} ORDER BY 1"):
            h.update(repr(row).encode())
    con.close()
    return h.hexdigest()


def _copy_bag(src: Path, dst: Path, topics: set, pose_dx: float = 0.0) -> None:
    """A copy of a bag with only some topics, poses shifted by pose_dx metres along x."""
    from rosbags.rosbag2 import Reader, Writer

    ts = typestore()
    with Reader(src) as r, Writer(dst, version=9) as w:
        conns = {}
        for c in r.connections:
            if c.topic in topics:
                conns[c.id] = w.add_connection(c.topic, c.msgtype, typestore=ts)
        for c, t, raw in r.messages(connections=[c for c in r.connections if c.topic in topics]):
            if pose_dx and c.msgtype == "geometry_msgs/msg/PoseStamped":
                msg = ts.deserialize_cdr(raw, c.msgtype)
                msg.pose.position.x += pose_dx
                raw = ts.serialize_cdr(msg, c.msgtype)
            w.write(conns[c.id], t, raw)


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    out = tmp_path_factory.mktemp("map") / "street"
    write_demo_bags(out, BagConfig(width=384, height=192, live_frames=10, seed=5, detections=True))
    return out


@pytest.fixture(scope="module")
def built(street):
    db = street.parent / "MAP.db"
    r = _cli("build", str(street / "map"), "-o", str(db), *EXT_MAP)
    assert r.returncode == 0, r.stderr
    assert "landmarks" in r.stdout and "triangulated" in r.stdout
    return db


def test_build_update_idempotent_show_history_export(street, built):
    db = street.parent / "MAP2.db"
    db.write_bytes(built.read_bytes())
    r = _cli("update", str(db), str(street / "drive"), *EXT_DRIVE)
    assert r.returncode == 0, r.stderr
    assert "written" in r.stdout and "frames read 10: processed 10" in r.stdout
    before = _digest(db)
    again = _cli("update", str(db), str(street / "drive"), *EXT_DRIVE)
    assert again.returncode == 0 and "already in the map" in again.stdout, again.stderr
    assert _digest(db) == before
    show = _cli("show", str(db))
    assert show.returncode == 0 and "confirmed changes" in show.stdout
    assert "bags: drive 1, survey 1" in show.stdout
    recs = [json.loads(x) for x in _cli("export", str(db)).stdout.splitlines()]
    assert recs and any(o["source"] == "drive" for r in recs for o in r["observations"])
    assert {r["status"] for r in recs} <= {"UNCHANGED", "CHANGED", "APPEARED", "DISAPPEARED", "UNOBSERVED"}
    seen = next(r for r in recs if r["evidence"]["same"] + r["evidence"]["changed"] + r["evidence"]["missed"])
    h = _cli("history", str(db), seen["id"])
    assert h.returncode == 0 and "event: created -> UNOBSERVED" in h.stdout and "drive 2" in h.stdout
    out = street.parent / "m.geojson"
    assert _cli("export", str(db), "--format", "geojson", "-o", str(out)).returncode == 0
    assert json.loads(out.read_text())["type"] == "FeatureCollection"
    bad = _cli("history", str(db), "999999")
    assert bad.returncode == 1 and "no landmark 999999" in bad.stderr and "Traceback" not in bad.stderr


def test_map_bag_without_poses_is_exit_2(street, tmp_path):
    bag = tmp_path / "noposes"
    _copy_bag(street / "map", bag, {"/map/camera/image_raw", "/map/camera/camera_info", "/map/camera/detections"})
    r = _cli("build", str(bag), "-o", str(tmp_path / "x.db"), *EXT_MAP)
    assert r.returncode == 2 and "landmarks need both" in r.stderr and "Traceback" not in r.stderr
    # one error line (the model's start-up domain note, a "model:" line, may come before it)
    assert len([ln for ln in r.stderr.strip().splitlines() if not ln.startswith("model:")]) == 1
    assert not (tmp_path / "x.db").exists()


def test_drive_far_from_every_landmark_leaves_the_store_unchanged(street, built, tmp_path):
    db = tmp_path / "MAP.db"
    db.write_bytes(built.read_bytes())
    far = tmp_path / "far"
    _copy_bag(street / "drive", far, {"/camera/image_raw", "/camera/camera_info", "/camera/pose",
                                      "/camera/detections"}, pose_dx=5000.0)
    before = _digest(db)
    r = _cli("update", str(db), str(far), *EXT_DRIVE)
    assert r.returncode == 1 and "added nothing" in r.stderr and "Traceback" not in r.stderr
    assert "no_keyframe_near 10" in r.stdout  # counted: every frame, with its reason
    assert _digest(db) == before
