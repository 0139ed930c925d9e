"""Our message types: real type hashes, and two rclpy nodes talking over Fast DDS."""
from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros  # skipped when rclpy is missing: test/conftest.py

UPSTREAM_DETECTION2DARRAY_HASH = "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968"
PEER = Path(__file__).with_name("ros_peer.py")


def _share(package: str) -> Path:
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory(package))


def test_detection2darray_type_hash_is_upstream():
    """The generated type description (rosidl) carries the upstream vision_msgs 4.1.1 hash."""
    desc = json.loads((_share("vision_msgs") / "msg" / "Detection2DArray.json").read_text())
    hashes = {h["type_name"]: h["hash_string"] for h in desc["type_hashes"]}
    assert hashes["vision_msgs/msg/Detection2DArray"] == UPSTREAM_DETECTION2DARRAY_HASH


def test_type_hash_independently_with_rosbags():
    """rosbags computes the same RIHS01 hash from the installed .msg definitions."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for pkg in ("vision_msgs", "objcd_msgs"):
        for msg in sorted((_share(pkg) / "msg").glob("*.msg")):
            types.update(get_types_from_msg(msg.read_text(), f"{pkg}/msg/{msg.stem}"))
    store.register(types)
    assert store.hash_rihs01("vision_msgs/msg/Detection2DArray") == UPSTREAM_DETECTION2DARRAY_HASH
    ours = json.loads((_share("objcd_msgs") / "msg" / "ObjectChangeArray.json").read_text())
    ours = {h["type_name"]: h["hash_string"] for h in ours["type_hashes"]}
    assert store.hash_rihs01("objcd_msgs/msg/ObjectChangeArray") == ours["objcd_msgs/msg/ObjectChangeArray"]


def test_object_change_constants_and_fields():
    from objcd_msgs.msg import ObjectChange, ObjectChangeArray

    from objcd_ros.model.status import ChangeStatus

    assert (ObjectChange.UNKNOWN, ObjectChange.UNCHANGED, ObjectChange.CHANGED, ObjectChange.APPEARED,
            ObjectChange.DISAPPEARED, ObjectChange.OUT_OF_VIEW) == (0, 1, 2, 3, 4, 5)
    assert {s.name: int(s) for s in ChangeStatus} == {n: getattr(ObjectChange, n) for n in ChangeStatus.__members__}
    assert ObjectChange().status == ObjectChange.UNKNOWN  # default-constructed says nothing
    assert ObjectChange.NO_DISTANCE == -1.0
    assert (ObjectChangeArray.SOURCE_NONE, ObjectChangeArray.SOURCE_POSES,
            ObjectChangeArray.SOURCE_ESTIMATED) == (0, 1, 2)
    from rclpy.serialization import deserialize_message, serialize_message

    msg = ObjectChangeArray()
    assert len(msg.fundamental_matrix) == 9
    msg.fundamental_matrix = [0.5] * 9
    msg.changes = [ObjectChange(status=ObjectChange.DISAPPEARED, keyframe_index=3, live_index=-1)]
    back = deserialize_message(serialize_message(msg), ObjectChangeArray)
    assert list(back.fundamental_matrix) == [0.5] * 9
    assert back.changes[0].status == ObjectChange.DISAPPEARED and back.changes[0].live_index == -1


def test_two_processes_exchange_messages_over_fast_dds():
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(1, 100)),
               RMW_IMPLEMENTATION="rmw_fastrtps_cpp", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    talker = subprocess.Popen([sys.executable, str(PEER), "talk"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        out = subprocess.run([sys.executable, str(PEER), "listen"], env=env, capture_output=True,
                             text=True, timeout=90)
    finally:
        talker.terminate()
        talker.wait(timeout=20)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["rmw"] == "rmw_fastrtps_cpp"
    assert got["frame_id"] == "camera_optical_frame"
    assert got["detections"][0] == {"class": "traffic_sign", "score": 0.9, "cx": 100.5, "cy": 200.25,
                                    "id": "traffic_sign-1"}
    assert len(got["detections"]) == 2
    ch = got["changes"]
    assert ch["keyframe_id"] == "kf-42" and ch["source"] == 2 and ch["inliers"] == 321
    assert ch["keyframe_sec"] == 1690000000 and ch["keyframe_frame"] == "map_camera_optical_frame"
    assert ch["distance"] == -1.0
    assert ch["F"] == [float(i) for i in range(9)]
    assert ch["status"] == [3] and ch["live_class"] == "traffic_sign" and ch["keyframe_index"] == -1
    # the hash the publisher announced over DDS is the upstream one
    assert any(UPSTREAM_DETECTION2DARRAY_HASH in h for h in got["type_hashes"]["detections"])
