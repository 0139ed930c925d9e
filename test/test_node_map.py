"""change_node on the object map (parameter map_db), end to end over Fast DDS.

The survey map is built and the drive folded in by the real map code (``test_mapping_live``'s
``survey`` fixture: ``build_map`` + ``update_map`` on ``test_mapping_cli``'s street). The
drive bag's frames are then published one by one to change nodes in their own processes
(``test_change_node``'s ``Peer`` and ``_start``):
- /m, map_db read-only: map_changes and map_markers per frame; the statuses it publishes are
  those ``objcd map update`` decided for the same frames; the store is not touched;
- /w, map_db_write with batches of 2 frames, killed with SIGKILL mid-drive: the store is
  consistent (integrity_check, ``objcd map show``), and holds exactly the evidence the node
  published for the frames it committed, at most one batch short;
- /e, a foreign map_db: configure fails with one logged line, the node keeps answering;
  then map_db empty: configured and active as today, no map topics.
"""
from __future__ import annotations

import json
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

try:
    import rclpy  # noqa: F401
except ImportError:  # the ros marker skips the module's tests (test/conftest.py)
    rclpy = None

pytestmark = pytest.mark.ros

from test_change_node import ENV, Peer, _start, _stop  # noqa: E402
from test_mapping_cli import street  # noqa: E402,F401 - fixture
from test_mapping_live import DRIVE_TOPIC, survey  # noqa: E402,F401 - fixture

LIVE = {"/camera/image_raw": "image", "/camera/camera_info": "camera_info", "/camera/pose": "pose",
        DRIVE_TOPIC: "detections"}
COMMON = ["-p", "detection_source:=external", "-p", "map_detections_topic:=/map/camera/detections",
          "-p", "threads:=1", "-p", "sync_timeout_s:=5.0", "-p", "queue_size:=16", "-p", "input_reliability:=reliable",
          "-p", "input_depth:=50", "-p", "publish_debug_image:=false"]
STATUS = {0: "UNOBSERVED", 1: "UNCHANGED", 2: "CHANGED", 3: "APPEARED", 4: "DISAPPEARED"}
KIND = {1: "same", 2: "changed", 3: "missed"}


class MapPeer(Peer):
    """test_change_node's Peer, also listening to map_changes and map_markers."""

    def __init__(self, ns: str) -> None:
        super().__init__(ns)
        from rclpy.qos import QoSProfile, QoSReliabilityPolicy
        from visualization_msgs.msg import MarkerArray

        from objcd_msgs.msg import MapLandmarkArray

        rel = QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE)
        self.node.create_subscription(MapLandmarkArray, f"{ns}/map_changes", self._cb("map_changes"), rel)
        self.node.create_subscription(MarkerArray, f"{ns}/map_markers", self._cb("map_markers"), rel)

    def markers(self) -> list:
        with self.lock:
            return list(self.got.get("map_markers", []))


def _drive_frames(bag: Path) -> list:
    """[(stamp_ns, {name: rclpy message})] of the drive bag, by stamp (the bag's own CDR bytes)."""
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader

    from objcd_ros.ros.rosio import msg_class

    by: dict = {}
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic in LIVE]
        for c, _t, raw in r.messages(connections=conns):
            msg = deserialize_message(bytes(raw), msg_class(c.msgtype))
            ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            by.setdefault(ns, {})[LIVE[c.topic]] = msg
    return sorted((ns, m) for ns, m in by.items() if "image" in m)


def _send_all(peer: MapPeer, frames: list, upto: int, output: str = "map_changes", timeout: float = 120.0) -> dict:
    """Publish frames[:upto] one at a time, each after the previous one's outputs: stamp -> output msg."""
    out = {}
    for ns, m in frames[:upto]:
        peer.send(ns, m["image"], m.get("camera_info"), m.get("pose"), m.get("detections"))
        got = peer.outputs(ns, names=("changes", output), timeout=timeout)
        out[ns] = got
    return out


def _wait_active(peer: MapPeer, ns: str, timeout: float = 180.0) -> None:
    peer.wait(lambda: peer.diagnostics(ns).get("state") == "active", timeout, f"{ns} active")


@pytest.fixture(scope="module")
def nodes(survey, tmp_path_factory):  # noqa: F811
    street_, db, updated, _values = survey
    tmp = tmp_path_factory.mktemp("node_map")
    dbs = {n: tmp / f"{n}.db" for n in ("m", "w")}
    for p in dbs.values():
        shutil.copy(db, p)
    foreign = tmp / "foreign.db"
    con = sqlite3.connect(foreign)
    con.execute("CREATE TABLE t(x)")
    con.close()
    bag = ["-p", f"map_bag:={street_ / 'map'}"]
    args = {"m": ["-r", "__ns:=/m", *COMMON, *bag, "-p", f"map_db:={dbs['m']}"],
            "w": ["-r", "__ns:=/w", *COMMON, *bag, "-p", f"map_db:={dbs['w']}", "-p", "map_db_write:=true",
                  "-p", "map_db_batch_frames:=2"],
            "e": ["-r", "__ns:=/e", *COMMON, *bag, "-p", f"map_db:={foreign}"]}
    logs = {n: open(tmp / f"{n}.log", "w") for n in args}
    procs = {n: _start(a, logs[n]) for n, a in args.items()}
    peers = {n: MapPeer(f"/{n}") for n in args}
    yield {"peers": peers, "procs": procs, "tmp": tmp, "dbs": dbs, "updated": updated, "survey_db": db,
           "frames": _drive_frames(street_ / "drive")}
    for p in peers.values():
        p.close()
    for p in procs.values():
        if p.poll() is None:
            _stop(p)
    for f in logs.values():
        f.close()


def _content(db: Path) -> str:
    con = sqlite3.connect(db)
    rows = [con.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall()
            for t in ("drives", "landmarks", "observations", "evidence", "events")]
    con.close()
    return repr(rows)


def test_map_changes_and_markers_are_what_map_update_decides(nodes):
    peer, frames, updated = nodes["peers"]["m"], nodes["frames"], nodes["updated"]
    before = _content(nodes["dbs"]["m"])
    _wait_active(peer, "/m")
    got = _send_all(peer, frames, len(frames))
    last = {}
    for ns, out in got.items():
        mc, ch = out["map_changes"], out["changes"]
        assert mc.header == ch.header and mc.map_frame_id == "map" and mc.drive_id.startswith("live:/m/change_node:")
        assert mc.landmarks_held > 0 and mc.landmarks_visible >= mc.landmarks_associated
        assert [int(lm.id) for lm in mc.landmarks] == sorted(int(lm.id) for lm in mc.landmarks)
        for lm in mc.landmarks:
            assert 0.0 <= lm.confidence <= 1.0 and (lm.live_index >= 0) == (lm.frame_evidence != 3)
            assert (lm.sigma_m == -1.0) if lm.tentative else lm.sigma_m >= 0
            last[int(lm.id)] = lm
        for c in ch.changes:  # the change head's probability (the shipped model compares it), -1 unmatched
            matched = c.live_index >= 0 and c.keyframe_index >= 0
            assert (0.0 <= c.change_probability <= 1.0) if matched else c.change_probability == -1.0
    assert sum(m["map_changes"].landmarks_associated for m in got.values()) > 0
    assert any(lm.tentative for lm in last.values())  # tentative survey landmarks: evidence on their rays
    # the statuses it published last are the update's, for every landmark the update's end-of-drive
    # candidates left alone (those add evidence only the end of a drive can give)
    con = sqlite3.connect(updated)
    rows = {r[0]: r[1:] for r in con.execute(
        "SELECT e.landmark_id, e.same, e.changed, e.missed, l.status, l.n_same, l.n_changed, l.n_missed FROM evidence e"
        " JOIN drives d ON d.id = e.drive_id JOIN landmarks l ON l.id = e.landmark_id WHERE d.kind = 'drive'")}
    con.close()
    session = {}
    for out in got.values():
        for lm in out["map_changes"].landmarks:
            k = session.setdefault(int(lm.id), [0, 0, 0])
            k[lm.frame_evidence - 1] += 1
    compared = 0
    for lid, (s, c, m, status, ts, tc, tm) in rows.items():
        if lid not in last or session[lid] != [s, c, m]:
            continue
        compared += 1
        lm = last[lid]
        assert STATUS[lm.status] == status, lid
        assert (lm.evidence_same, lm.evidence_changed, lm.evidence_missed) == (ts, tc, tm)
    assert compared >= max(1, len(last) - 2), (compared, len(last))
    # markers: DELETEALL, then a cube and a label per held landmark (ids = landmark ids), coloured by status
    arr = peer.wait(lambda: peer.markers(), 10, "map_markers")[-1]
    assert arr.markers[0].action == 3
    cubes = [m for m in arr.markers[1:] if m.ns == "objcd_map"]
    labels = [m for m in arr.markers[1:] if m.ns == "objcd_map/labels"]
    assert len(cubes) == len(labels) == got[frames[-1][0]]["map_changes"].landmarks_held
    assert all(m.header.frame_id == "map" and m.type == 1 for m in cubes) and all(m.type == 9 for m in labels)
    for lid, lm in last.items():
        if lm.tentative:  # no position: no marker
            assert not [m for m in cubes if m.id == lid]
            continue
        (cube,) = [m for m in cubes if m.id == lid]
        (label,) = [m for m in labels if m.id == lid]
        assert STATUS[lm.status] in label.text and abs(cube.pose.position.x - lm.position.x) < 1e-9
    diag = peer.wait(lambda: (d := peer.diagnostics("/m")).get("map_frames") == str(len(frames)) and d, 10,
                     "diagnostics after the last frame")
    assert int(diag["map_landmarks_held"]) == got[frames[-1][0]]["map_changes"].landmarks_held > 0
    assert int(diag["map_landmarks_visible"]) == got[frames[-1][0]]["map_changes"].landmarks_visible
    assert "map_db_batches_written" not in diag
    assert _content(nodes["dbs"]["m"]) == before  # read-only: the store is untouched


def test_map_db_write_killed_with_sigkill_keeps_a_consistent_store(nodes):
    peer, frames, proc, db = nodes["peers"]["w"], nodes["frames"], nodes["procs"]["w"], nodes["dbs"]["w"]
    _wait_active(peer, "/w")
    upto = 7
    got = _send_all(peer, frames, upto)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=20)
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    row = con.execute("SELECT id, fingerprint, frames, last_stamp_ns, stats FROM drives WHERE kind = 'drive'"
                      ).fetchone()
    assert row is not None, "no batch was committed"
    did, fp, n, last_ns, stats = row
    assert fp == got[frames[0][0]]["map_changes"].drive_id
    # batches of 2: frames 1-6 were handed to the writer, frame 7 waits for its batch; at most one batch is lost
    assert n in (4, 6) and json.loads(stats)["batches"] == n // 2 and last_ns == frames[n - 1][0]
    published: dict = {}
    for ns, _m in frames[:n]:
        for lm in got[ns]["map_changes"].landmarks:
            k = published.setdefault(int(lm.id), [0, 0, 0])
            k[lm.frame_evidence - 1] += 1
    stored = {r[0]: list(r[1:]) for r in con.execute(
        "SELECT landmark_id, same, changed, missed FROM evidence WHERE drive_id = ?", (did,))}
    assert stored == published
    n_obs = con.execute("SELECT COUNT(*) FROM observations WHERE drive_id = ?", (did,)).fetchone()[0]
    assert n_obs == sum(s + c for s, c, _m in published.values())
    con.close()
    show = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "map", "show", str(db)], capture_output=True,
                          text=True, timeout=120, env=ENV)
    assert show.returncode == 0 and "Traceback" not in show.stderr, show.stderr


def test_a_foreign_map_db_fails_configure_cleanly_and_empty_is_todays_node(nodes):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    peer, frames, tmp = nodes["peers"]["e"], nodes["frames"], nodes["tmp"]
    log = tmp / "e.log"
    peer.wait(lambda: "configure failed: " in log.read_text(), 180, "the configure error in the log")
    text = log.read_text()
    (line,) = [ln for ln in text.splitlines() if "configure failed: " in ln]
    assert "map_db" in line and "not an objcd map store" in line and "foreign.db" in line
    assert "Traceback" not in text
    assert peer.call(GetState, "/e/change_node/get_state", GetState.Request()).current_state.label == "unconfigured"
    req = SetParameters.Request(parameters=[Parameter(name="map_db", value=ParameterValue(
        type=ParameterType.PARAMETER_STRING, string_value=""))])
    assert peer.call(SetParameters, "/e/change_node/set_parameters", req).results[0].successful
    for tid in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
        assert peer.call(ChangeState, "/e/change_node/change_state",
                         ChangeState.Request(transition=Transition(id=tid)), timeout=180).success
    ns, m = frames[0]
    peer.send(ns, m["image"], m.get("camera_info"), m.get("pose"), m.get("detections"))
    peer.outputs(ns, timeout=120)
    assert not peer.node.get_publishers_info_by_topic("/e/map_changes")
    assert not peer.node.get_publishers_info_by_topic("/e/map_markers")
    assert "map_landmarks_held" not in peer.wait(lambda: peer.diagnostics("/e"), 10, "diagnostics")


def test_map_messages_are_in_the_rosbags_typestore_with_the_same_bytes():
    """record / replay carry map_changes and map_markers: the rosbags typestore knows the new objcd_msgs
    types (registered from the .msg files) and serializes what rclpy does (compared after reading both
    back: CDR padding bytes are unspecified)."""
    import numpy as np
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray

    from objcd_msgs.msg import MapLandmarkArray

    from objcd_ros.bags.typestore import typestore
    from objcd_ros.mapping.evidence import Counts, Landmark
    from objcd_ros.mapping.live import FrameMap, LandmarkState
    from objcd_ros.mapping.observe import FrameStats
    from objcd_ros.ros import convert, map_msgs

    lm = Landmark("traffic_sign", np.array([12.5, -3.0, 1.25]), np.array([0.6, 0.8]), 0.2, id=7)
    tent = Landmark("trash_bin", None, np.array([0.5, 1.0]), id=9)
    fm = FrameMap(5, FrameStats(visible=2, associated=1, missed=1), 2, [
        LandmarkState(lm, "CHANGED", 0.75, Counts(2, 5, 1, 0), "changed", 3, 0.9),
        LandmarkState(tent, "UNOBSERVED", 0.0, Counts(), "missed")])
    rb = convert.RosbagsTypes(typestore())
    for types in (convert.RCLPY, rb):
        assert types.const("objcd_msgs/msg/MapLandmark", "NO_SCORE") == -1.0
    header = (convert.header_msg(5, "cam"), convert.header_msg(5, "cam", rb))
    a = map_msgs.map_changes_msg(fm, header[0], "map", "live:x")
    b = map_msgs.map_changes_msg(fm, header[1], "map", "live:x", rb)
    assert deserialize_message(serialize_message(a), MapLandmarkArray) == deserialize_message(rb.serialize(b),
                                                                                              MapLandmarkArray)
    assert a.landmarks[1].sigma_m == -1.0 and a.landmarks[1].change_score == -1.0 and a.landmarks[1].tentative
    mk = [(lm, "CHANGED", 0.75), (tent, "UNOBSERVED", 0.0)]
    m1 = map_msgs.markers_msg(mk, convert.header_msg(5, "map"))
    m2 = map_msgs.markers_msg(mk, convert.header_msg(5, "map", rb), rb)
    assert deserialize_message(serialize_message(m1), MarkerArray) == deserialize_message(rb.serialize(m2),
                                                                                          MarkerArray)
    assert [m.id for m in m1.markers] == [0, 7, 7] and m1.markers[1].color.r == 1.0  # tentative: no marker


def test_map_db_write_then_sigint_flushes_the_last_batch_as_the_end_of_the_drive(nodes):
    """/m reconfigured with map_db_write (batches of 10 frames): 3 frames, then SIGINT: the node writes
    the partial batch as the drive's last one before it exits (exit code 0)."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    peer, frames, proc, db = nodes["peers"]["m"], nodes["frames"], nodes["procs"]["m"], nodes["dbs"]["m"]
    _wait_active(peer, "/m")

    def change(tid):
        assert peer.call(ChangeState, "/m/change_node/change_state",
                         ChangeState.Request(transition=Transition(id=tid)), timeout=180).success

    change(Transition.TRANSITION_DEACTIVATE)
    change(Transition.TRANSITION_CLEANUP)
    req = SetParameters.Request(parameters=[Parameter(name="map_db_write", value=ParameterValue(
        type=ParameterType.PARAMETER_BOOL, bool_value=True))])
    assert peer.call(SetParameters, "/m/change_node/set_parameters", req).results[0].successful
    change(Transition.TRANSITION_CONFIGURE)
    change(Transition.TRANSITION_ACTIVATE)
    with peer.lock:
        peer.got.clear()
    got = _send_all(peer, frames, 3)
    drive = got[frames[0][0]]["map_changes"].drive_id
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0
    con = sqlite3.connect(db)
    row = con.execute("SELECT frames, stats FROM drives WHERE fingerprint = ?", (drive,)).fetchone()
    stored = {r[0]: list(r[1:]) for r in con.execute(
        "SELECT e.landmark_id, e.same, e.changed, e.missed FROM evidence e JOIN drives d ON d.id = e.drive_id"
        " WHERE d.fingerprint = ?", (drive,))}
    con.close()
    assert row is not None and row[0] == 3 and json.loads(row[1])["final"] is True
    published: dict = {}
    for out in got.values():
        for lm in out["map_changes"].landmarks:
            published.setdefault(int(lm.id), [0, 0, 0])[lm.frame_evidence - 1] += 1
    for lid, counts in published.items():  # end-of-drive candidates may add changed evidence, nothing else
        assert stored[lid][0] == counts[0] and stored[lid][2] == counts[2] and stored[lid][1] >= counts[1]
