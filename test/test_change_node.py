"""change_node end to end: the node in its own process (entry point), real rclpy over Fast DDS.

Both nodes run the shipped model. Node A (namespace /a): external detections, method
nn, a map keyframe from a bag and a second one latched on keyframe/*; checks
statuses, headers, sizes, bad inputs, run-time parameters, OUT_OF_VIEW, diagnostics.
Node B (/b): autostart off, driven through the lifecycle services, compressed input,
the model's own detector on a geometry test scene it was not trained for (whatever it
finds): the structure of the outputs. Node C: a bad parameter file is refused.

Why node A's statuses are deterministic whatever the weights: with method nn, live
and keyframe crops that are pixel-identical (same image, same boxes) have
identical node features, so each object's best partner both ways is itself
(cosine 1), gamma 0 leaves the decision to that mutual argmax, and the change
distance of identical features is 0 (UNCHANGED).
"""
from __future__ import annotations

import math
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

try:
    import rclpy
except ImportError:  # the ros marker skips the module's tests (test/conftest.py)
    rclpy = None

pytestmark = pytest.mark.ros

from objcd_ros.data.camera import camera_pose  # noqa: E402
from objcd_ros.geometry.synthetic import intrinsics, render, street_scene  # noqa: E402

BIN = Path(sys.executable).parent
W, H = 320, 180
K = intrinsics(W, H, 70.0)
BOXES = np.array([[20, 40, 80, 150], [110, 30, 160, 120], [200, 60, 260, 170], [270, 20, 310, 90]], np.float32)
NAMES = ["sign", "pole", "bin", "sign"]
KF1_NS = 1_000 * 10**9
KF2_NS = 1_001 * 10**9
T_KF1 = camera_pose(0, 0, 1.5)
T_KF2 = camera_pose(8, 0, 1.5)
ENV = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(120, 200)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
           ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1")
UNCHANGED, CHANGED, APPEARED, DISAPPEARED, OUT_OF_VIEW = 1, 2, 3, 4, 5


# ------------------------------------------------------------------ messages
def _header(ns: int, frame: str):
    from std_msgs.msg import Header

    h = Header(frame_id=frame)
    h.stamp.sec, h.stamp.nanosec = ns // 10**9, ns % 10**9
    return h


def image_msg(ns, bgr, frame="cam", encoding="bgr8"):
    from sensor_msgs.msg import Image

    m = Image(header=_header(ns, frame), height=bgr.shape[0], width=bgr.shape[1], encoding=encoding,
              step=bgr.shape[1] * 3)
    m.data = np.ascontiguousarray(bgr).tobytes()
    return m


def info_msg(ns, k=K, w=W, h=H, frame="cam"):
    from sensor_msgs.msg import CameraInfo

    m = CameraInfo(header=_header(ns, frame), width=w, height=h, distortion_model="plumb_bob")
    m.k = [float(v) for v in np.asarray(k).reshape(9)]
    return m


def pose_msg(ns, T):
    from geometry_msgs.msg import PoseStamped
    from scipy.spatial.transform import Rotation

    m = PoseStamped(header=_header(ns, "map"))
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in T[:3, 3])
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = (
        float(x), float(y), float(z), float(w))
    return m


def dets_msg(ns, boxes, names, frame="cam"):
    from vision_msgs.msg import Detection2D, Detection2DArray, ObjectHypothesisWithPose

    arr = Detection2DArray(header=_header(ns, frame))
    for b, n in zip(boxes, names):
        d = Detection2D(header=arr.header)
        d.bbox.center.position.x, d.bbox.center.position.y = float(b[0] + b[2]) / 2, float(b[1] + b[3]) / 2
        d.bbox.size_x, d.bbox.size_y = float(b[2] - b[0]), float(b[3] - b[1])
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id, h.hypothesis.score = n, 0.9
        d.results = [h]
        arr.detections.append(d)
    return arr


def write_map_bag(path: Path, image: np.ndarray, storage: str = "mcap") -> None:
    """One keyframe (image, camera_info, pose, detections) in a bag, written with rosbags."""
    from ament_index_python.packages import get_package_share_directory
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    share = Path(get_package_share_directory("vision_msgs")) / "msg"
    types = {}
    for f in share.glob("*.msg"):
        types.update(get_types_from_msg(f.read_text(), f"vision_msgs/msg/{f.stem}"))
    store.register(types)
    items = [("/map/camera/image_raw", "sensor_msgs/msg/Image", image_msg(KF1_NS, image, "map_cam")),
             ("/map/camera/camera_info", "sensor_msgs/msg/CameraInfo", info_msg(KF1_NS, frame="map_cam")),
             ("/map/camera/pose", "geometry_msgs/msg/PoseStamped", pose_msg(KF1_NS, T_KF1)),
             ("/map/camera/detections", "vision_msgs/msg/Detection2DArray", dets_msg(KF1_NS, BOXES, NAMES, "map_cam"))]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        for topic, typ, msg in items:
            conn = w.add_connection(topic, typ, typestore=store)
            w.write(conn, KF1_NS, serialize_message(msg))


# ------------------------------------------------------------------ the test peer
class Peer:
    """The test's own rclpy node: publishers to and subscribers on one change_node."""

    def __init__(self, ns: str, compressed: bool = False) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image
        from vision_msgs.msg import Detection2DArray, LabelInfo

        from objcd_msgs.msg import ObjectChangeArray

        import rclpy.executors

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=int(ENV["ROS_DOMAIN_ID"]))
        self.node = rclpy.create_node(f"peer_{ns.strip('/')}", context=self.ctx)
        self.ns = ns
        rel = QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        img_t, sfx = (CompressedImage, "/compressed") if compressed else (Image, "")
        pub = self.node.create_publisher
        self.pub = {"image": pub(img_t, f"{ns}/camera/image_raw{sfx}", rel),
                    "camera_info": pub(CameraInfo, f"{ns}/camera/camera_info", rel),
                    "pose": pub(PoseStamped, f"{ns}/camera/pose", rel),
                    "detections": pub(Detection2DArray, f"{ns}/camera/detections", rel),
                    "kf_image": pub(img_t, f"{ns}/keyframe/image{sfx}", latched),
                    "kf_camera_info": pub(CameraInfo, f"{ns}/keyframe/camera_info", latched),
                    "kf_pose": pub(PoseStamped, f"{ns}/keyframe/pose", latched),
                    "kf_detections": pub(Detection2DArray, f"{ns}/keyframe/external_detections", latched)}
        self.got: dict = {}
        self.lock = threading.Lock()
        outs = {"detections": Detection2DArray, "keyframe_detections": Detection2DArray,
                "changes": ObjectChangeArray, "change_mask": Image, "keyframe_change_mask": Image,
                "debug_image": Image}
        for name, t in outs.items():
            self.node.create_subscription(t, f"{ns}/{name}", self._cb(name), rel)
        self.node.create_subscription(LabelInfo, f"{ns}/label_info", self._cb("label_info"), latched)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._cb("diagnostics"), rel)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _cb(self, name):
        def cb(msg):
            with self.lock:
                self.got.setdefault(name, []).append(msg)
        return cb

    def by_stamp(self, name: str, ns: int) -> list:
        with self.lock:
            return [m for m in self.got.get(name, []) if m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == ns]

    def wait(self, pred, timeout: float = 30.0, what: str = ""):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            r = pred()
            if r:
                return r
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout} s waiting for {what() if callable(what) else what}")

    def outputs(self, ns: int, names=("detections", "keyframe_detections", "changes", "change_mask",
                                      "keyframe_change_mask"), timeout: float = 30.0) -> dict:
        def ready():
            got = {n: self.by_stamp(n, ns) for n in names}
            return got if all(got.values()) else None
        got = self.wait(ready, timeout, f"outputs of stamp {ns}")
        return {n: v[-1] for n, v in got.items()}

    def send(self, ns, image, info=None, pose=None, dets=None, keyframe=False):
        p = "kf_" if keyframe else ""
        for name, msg in (("camera_info", info), ("pose", pose), ("detections", dets)):
            if msg is not None:
                self.pub[p + name].publish(msg)
        time.sleep(0.05)  # companions first, so the synchroniser knows to wait for them
        self.pub[p + "image"].publish(image)

    def diagnostics(self, node_ns: str) -> dict:
        with self.lock:
            for arr in reversed(self.got.get("diagnostics", [])):
                for st in arr.status:
                    if st.hardware_id == f"{node_ns}/change_node":
                        return {kv.key: kv.value for kv in st.values}
        return {}

    def call(self, srv_type, name: str, request, timeout: float = 30.0):
        cli = self.node.create_client(srv_type, name)
        assert cli.wait_for_service(timeout_sec=timeout), f"service {name} not available"
        fut = cli.call_async(request)
        self.wait(fut.done, timeout, f"response of {name}")
        return fut.result()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _start(args, log):
    return subprocess.Popen([str(BIN / "change_node"), "--ros-args", *args], env=ENV, stdout=log,
                            stderr=subprocess.STDOUT, text=True)


def _stop(proc):
    proc.send_signal(2)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def scene_images():
    scene = street_scene(np.random.default_rng(3))
    return render(scene, K, np.eye(4), (W, H))


@pytest.fixture(scope="module")
def nodes(tmp_path_factory, scene_images):
    saved = {k: os.environ.get(k) for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "RMW_IMPLEMENTATION")}
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", RMW_IMPLEMENTATION="rmw_fastrtps_cpp")
    tmp = tmp_path_factory.mktemp("node")
    write_map_bag(tmp / "map_bag", scene_images)
    params = tmp / "a.yaml"
    params.write_text(f"""/**:
  ros__parameters:
    detection_source: external
    method: nn
    gamma: 0.0
    map_bag: {tmp / 'map_bag'}
    map_detections_topic: /map/camera/detections
    sync_tolerance_s: 0.0
    sync_timeout_s: 5.0  # a lost small sample is repaired at Fast DDS' 3 s heartbeat: still paired
    queue_size: 4
    threads: 1
    input_reliability: reliable  # a burst under best effort is mostly lost in DDS before the node's queue
    input_depth: 20              # ... and KEEP_LAST 5 would drop it in the reader (node b keeps the defaults)
""")
    logs = {n: open(tmp / f"{n}.log", "w") for n in ("a", "b")}
    procs = {"a": _start(["-r", "__ns:=/a", "--params-file", str(params)], logs["a"]),
             "b": _start(["-r", "__ns:=/b", "-p", "autostart:=false", "-p", "input_transport:=compressed",
                          "-p", "use_pose:=false", "-p", "threads:=1", "-p", "sync_timeout_s:=5.0"], logs["b"])}
    peers = {"a": Peer("/a"), "b": Peer("/b", compressed=True)}
    yield peers, procs, tmp
    for p in peers.values():
        p.close()
    for p in procs.values():
        _stop(p)
    for f in logs.values():
        f.close()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_map_bag_keyframes_are_read_with_rosbags(tmp_path, scene_images, storage):
    """The node's map-bag reader alone (no node): both storages, companions paired by stamp."""
    from objcd_ros.pipeline.map_bag import read_keyframes

    write_map_bag(tmp_path / "bag", scene_images, storage)
    (frame,) = list(read_keyframes(str(tmp_path / "bag"), "/map/camera/image_raw", "/map/camera/camera_info",
                                   "/map/camera/pose", "/map/camera/detections"))
    assert frame.stamp_ns == KF1_NS and frame.frame_id == "map_cam"
    assert np.array_equal(frame.image, scene_images) and np.allclose(frame.K, K)
    assert np.allclose(frame.pose, T_KF1, atol=1e-9) and frame.detections.class_names == NAMES
    with pytest.raises(ValueError, match="no image topic /nope"):
        list(read_keyframes(str(tmp_path / "bag"), "/nope"))


def _log(tmp, name):
    return (tmp / f"{name}.log").read_text()[-3000:]


def _stamp(m) -> int:
    return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec


def test_node_a_map_bag_keyframe_statuses_outputs_and_external_detections(nodes, scene_images):
    peers, procs, tmp = nodes
    a = peers["a"]
    a.wait(lambda: a.got.get("label_info"), 90, "label_info of node a (active)")
    assert procs["a"].poll() is None, _log(tmp, "a")
    a.wait(lambda: all(p.get_subscription_count() > 0 for k, p in a.pub.items() if not k.startswith("kf_")),
           30, "node a's subscriptions")
    a.wait(lambda: a.node.count_publishers("/a/debug_image") > 0, 30, "debug_image publisher")
    ns = 2_000 * 10**9 + 5
    live_boxes = np.vstack([BOXES[[0, 1, 3]], [[170, 130, 195, 175]]])
    live_names = ["sign", "pole", "sign", "bollard"]  # "bollard" is not a class of the model
    a.send(ns, image_msg(ns, scene_images), info_msg(ns), pose_msg(ns, T_KF1), dets_msg(ns, live_boxes, live_names))
    out = a.outputs(ns)
    for m in out.values():
        assert (m.header.frame_id, _stamp(m)) == ("cam", ns)
    ch = out["changes"]
    st = {(c.live_index, c.keyframe_index): c.status for c in ch.changes}
    assert st == {(0, 0): UNCHANGED, (1, 1): UNCHANGED, (2, 3): UNCHANGED, (3, -1): APPEARED, (-1, 2): DISAPPEARED}
    assert ch.map_keyframe_id == "map_cam@1000.000000000" and ch.keyframe_header.frame_id == "map_cam"
    assert ch.keyframe_header.stamp.sec * 10**9 + ch.keyframe_header.stamp.nanosec == KF1_NS
    assert ch.fundamental_source == 0 and list(ch.fundamental_matrix) == [0.0] * 9  # same centre: no baseline
    det = out["detections"]
    assert [d.results[0].hypothesis.class_id for d in det.detections] == live_names  # external ones used
    assert [round(d.bbox.size_x) for d in det.detections] == [60, 50, 40, 25]
    kd = out["keyframe_detections"]
    assert [d.id for d in kd.detections] == [f"map_cam@1000.000000000/{i}" for i in range(4)]
    for c in ch.changes:
        assert not math.isnan(c.change_distance) and not math.isnan(c.match_confidence)
        if c.keyframe_index >= 0:
            assert c.map_object_id == kd.detections[c.keyframe_index].id
        if c.status in (APPEARED, DISAPPEARED):
            assert c.change_distance == -1.0
    cm, km = out["change_mask"], out["keyframe_change_mask"]
    assert (cm.height, cm.width, cm.encoding, km.height, km.width, km.encoding) == (H, W, "mono8", H, W, "mono8")
    assert len(cm.data) == H * W
    # debug_image is rendered only while someone subscribes: once the node has seen our
    # subscription, the next frame has one
    for k in range(1, 6):
        if a.by_stamp("debug_image", ns + k - 1):
            break
        a.send(ns + k, image_msg(ns + k, scene_images), info_msg(ns + k), pose_msg(ns + k, T_KF1),
               dets_msg(ns + k, live_boxes, live_names))
        a.outputs(ns + k)
        time.sleep(0.5)
    dbg = [m for k in range(6) for m in a.by_stamp("debug_image", ns + k)][0]
    assert dbg.encoding == "rgb8" and dbg.width == 2 * W and dbg.height > H
    li = a.got["label_info"][-1]
    from objcd_ros.pipeline import load_model  # the node's model: the shipped one, else the stand-in

    classes = list(load_model(warn=lambda s: None).model.cfg.classes)
    assert [c.class_name for c in li.class_map] == classes and [c.class_id for c in li.class_map] == list(range(len(classes)))


def test_node_a_bad_inputs_are_skipped_and_counted_and_the_node_keeps_answering(nodes, scene_images):
    peers, procs, tmp = nodes
    a = peers["a"]
    a.wait(lambda: a.got.get("label_info"), 90, "node a active")
    good_dets = lambda ns: dets_msg(ns, BOXES, NAMES)  # noqa: E731
    base = 3_000 * 10**9
    bad = []
    m = image_msg(base + 1, scene_images)
    m.step = 100
    bad.append(("bad_image", m, info_msg(base + 1), pose_msg(base + 1, T_KF1)))
    m = image_msg(base + 2, scene_images)
    m.data = m.data[:1000]
    bad.append(("bad_image", m, info_msg(base + 2), pose_msg(base + 2, T_KF1)))
    m = image_msg(base + 3, scene_images)
    m.encoding = "yuv422"
    bad.append(("bad_image", m, info_msg(base + 3), pose_msg(base + 3, T_KF1)))
    m = image_msg(base + 4, scene_images)
    m.height = m.width = 0
    m.step = 0
    m.data = b""
    bad.append(("bad_image", m, info_msg(base + 4), pose_msg(base + 4, T_KF1)))
    m = image_msg(base + 5, scene_images)
    m.height, m.width, m.step = 100000, 100000, 300000
    bad.append(("image_too_large", m, info_msg(base + 5), pose_msg(base + 5, T_KF1)))
    nan_k = K.copy()
    nan_k[0, 0] = float("nan")
    bad.append(("bad_camera_info", image_msg(base + 6, scene_images), info_msg(base + 6, nan_k), pose_msg(base + 6, T_KF1)))
    bad.append(("bad_camera_info", image_msg(base + 7, scene_images), info_msg(base + 7, np.zeros((3, 3))),
                pose_msg(base + 7, T_KF1)))
    bad.append(("camera_info_mismatch", image_msg(base + 8, scene_images), info_msg(base + 8, w=640, h=360),
                pose_msg(base + 8, T_KF1)))
    p = pose_msg(base + 9, T_KF1)
    p.pose.position.x = float("nan")
    bad.append(("bad_pose", image_msg(base + 9, scene_images), info_msg(base + 9), p))
    d = good_dets(base + 10)
    d.detections[0].bbox.size_x = float("nan")
    bad.append(("bad_detections", image_msg(base + 10, scene_images), info_msg(base + 10), pose_msg(base + 10, T_KF1),
                d))
    for item in bad:
        reason, img, info, pose = item[:4]
        ns = _stamp(img)
        a.send(ns, img, info, pose, item[4] if len(item) > 4 else good_dets(ns))
        time.sleep(0.3)  # one at a time, so no frame is dropped by the latest-frame-wins queue
    ns = base + 100
    a.send(ns, image_msg(ns, scene_images), info_msg(ns), pose_msg(ns, T_KF1), good_dets(ns))
    out = a.outputs(ns)
    assert len(out["changes"].changes) == 4
    assert procs["a"].poll() is None
    for stamp in range(base + 1, base + 11):
        assert not a.by_stamp("changes", stamp)  # no output for any bad frame
    ns = base + 101  # a 20000 x 20000 box (issue 17): clipped to the image before any mask is pasted
    huge = np.vstack([BOXES, [[-9990, -9990, 10010, 10010]]]).astype(np.float32)
    a.send(ns, image_msg(ns, scene_images), info_msg(ns), pose_msg(ns, T_KF1), dets_msg(ns, huge, NAMES + ["bin"]))
    assert a.outputs(ns)["changes"].changes
    want = {"bad_image": 4, "image_too_large": 1, "bad_camera_info": 2, "camera_info_mismatch": 1, "bad_pose": 1, "bad_detections": 1}

    def counted():
        dg = a.diagnostics("/a")
        return dg if dg and int(dg["frames_out"]) >= 2 and int(dg["clipped_detections"]) >= 1 and all(
            int(dg[f"skipped_{k}"]) >= v for k, v in want.items()) else None  # a diagnostics message after the huge box
    dg = a.wait(counted, 15, f"diagnostics counting {want}")
    assert dg["state"] == "active" and int(dg["frames_out"]) >= 2 and float(dg["latency_p95_ms"]) > 0
    assert int(dg["clipped_detections"]) >= 1


def test_node_a_parameters_at_run_time_latched_keyframe_and_out_of_view(nodes, scene_images):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    peers, procs, tmp = nodes
    a = peers["a"]
    a.wait(lambda: a.got.get("label_info"), 90, "node a active")

    def set_params(**kw):
        req = SetParameters.Request()
        for k, v in kw.items():
            pv = (ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v)) if isinstance(v, float)
                  else ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=v))
            req.parameters.append(Parameter(name=k, value=pv))
        return a.call(SetParameters, "/a/change_node/set_parameters", req).results

    r = set_params(gamma=2.0)
    assert not r[0].successful and "gamma" in r[0].reason and "1.0" in r[0].reason
    r = set_params(method="gmn")  # a configure-time parameter: not while active
    assert not r[0].successful and "read at configure" in r[0].reason and "inactive" in r[0].reason
    r = set_params(visibility_near_m=500.0)
    assert not r[0].successful and "must be below" in r[0].reason
    # a second keyframe, latched on keyframe/* with its own external detections
    kf2_img = np.ascontiguousarray(scene_images[:, ::-1])
    kf2_boxes = np.array([[10, 10, 60, 60], [100, 50, 150, 170]], np.float32)
    a.send(KF2_NS, image_msg(KF2_NS, kf2_img, "map_cam"), info_msg(KF2_NS, frame="map_cam"),
           pose_msg(KF2_NS, T_KF2), dets_msg(KF2_NS, kf2_boxes, ["bin", "bin"], "map_cam"), keyframe=True)
    a.wait(lambda: a.diagnostics("/a").get("keyframes_held") == "2", 20, "the latched keyframe")
    assert a.diagnostics("/a").get("keyframes_evicted") == "0"  # capacity 50: nothing dropped
    ns = 4_000 * 10**9
    a.send(ns, image_msg(ns, kf2_img), info_msg(ns), pose_msg(ns, camera_pose(7.5, 0.2, 1.5)),
           dets_msg(ns, kf2_boxes, ["bin", "bin"]))
    ch = a.outputs(ns)["changes"]
    assert ch.map_keyframe_id == "map_cam@1001.000000000"  # the nearest keyframe
    assert ch.fundamental_source == 1  # poses and K on both sides, with a baseline
    assert [c.status for c in ch.changes] == [UNCHANGED, UNCHANGED]
    # looking back from the first keyframe's position: nothing it saw can be in view
    behind = camera_pose(0.3, 0, 1.5, yaw=math.radians(180))
    ns = 4_001 * 10**9
    a.send(ns, image_msg(ns, scene_images), info_msg(ns), pose_msg(ns, behind), dets_msg(ns, BOXES[:0], []))
    time.sleep(1.0)
    assert not a.by_stamp("changes", ns)  # 180 deg is beyond keyframe_max_angle_deg: no keyframe
    a.wait(lambda: int(a.diagnostics("/a").get("skipped_no_keyframe_near", 0)) >= 1, 10, "no_keyframe_near count")
    r = set_params(keyframe_max_angle_deg=180.0)
    assert r[0].successful
    ns = 4_002 * 10**9
    a.send(ns, image_msg(ns, scene_images), info_msg(ns), pose_msg(ns, behind), dets_msg(ns, BOXES[:0], []))
    ch = a.outputs(ns)["changes"]
    assert ch.map_keyframe_id == "map_cam@1000.000000000"
    assert [c.status for c in ch.changes] == [OUT_OF_VIEW] * 4


def test_node_a_burst_latest_frame_wins_and_every_frame_is_accounted_for(nodes, scene_images):
    peers, procs, tmp = nodes
    a = peers["a"]
    a.wait(lambda: a.got.get("label_info"), 90, "node a active")
    base = 6_000 * 10**9
    for k in range(12):  # companions first, then the 12 images back to back (queue_size 4)
        ns = base + k
        a.pub["camera_info"].publish(info_msg(ns))
        a.pub["pose"].publish(pose_msg(ns, T_KF1))
        a.pub["detections"].publish(dets_msg(ns, BOXES, NAMES))
    time.sleep(0.2)
    images = [image_msg(base + k, scene_images) for k in range(12)]
    for m in images:
        a.pub["image"].publish(m)
    last = base + 11
    a.outputs(last)  # the newest frame is always processed

    seen = {}

    def settled():
        dg = seen["dg"] = a.diagnostics("/a")
        if not dg:
            return None
        done = int(dg["frames_out"]) + int(dg["skipped_total"])
        return dg if done == int(dg["frames_in"]) and int(dg["skipped_queue_dropped"]) >= 1 else None
    dg = a.wait(settled, 20, lambda: "frames_in == frames_out + skipped_total with queue drops: " + str(
        {k: v for k, v in seen.get("dg", {}).items() if k.startswith(("frames", "skipped", "missing")) and v != "0"}))
    assert dg["queue_drops"] == dg["skipped_queue_dropped"]
    got = [k for k in range(12) if a.by_stamp("changes", base + k)]
    assert got[-1] == 11 and len(got) < 12


def test_node_b_lifecycle_services_compressed_input_and_latched_keyframe(nodes, scene_images):
    from lifecycle_msgs.msg import State, Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    peers, procs, tmp = nodes
    b = peers["b"]

    def state():
        return b.call(GetState, "/b/change_node/get_state", GetState.Request(), 60).current_state.id

    def change(tid):
        return b.call(ChangeState, "/b/change_node/change_state",
                      ChangeState.Request(transition=Transition(id=tid)), 90).success

    assert state() == State.PRIMARY_STATE_UNCONFIGURED, _log(tmp, "b")
    assert change(Transition.TRANSITION_CONFIGURE) and state() == State.PRIMARY_STATE_INACTIVE
    from sensor_msgs.msg import CompressedImage

    def jpeg(ns, img, frame):
        m = CompressedImage(header=_header(ns, frame), format="jpeg")
        m.data = cv2.imencode(".jpg", img)[1].tobytes()
        return m
    b.send(KF1_NS, jpeg(KF1_NS, scene_images, "map_cam"), info_msg(KF1_NS, frame="map_cam"), keyframe=True)
    assert change(Transition.TRANSITION_ACTIVATE) and state() == State.PRIMARY_STATE_ACTIVE
    b.wait(lambda: b.got.get("label_info"), 30, "label_info of node b")
    b.wait(lambda: b.diagnostics("/b").get("keyframes_held") == "1", 30, "node b's latched keyframe")
    b.wait(lambda: b.pub["image"].get_subscription_count() > 0 and b.pub["camera_info"].get_subscription_count() > 0,
           30, "node b's subscriptions")
    ns = 5_000 * 10**9
    b.send(ns, jpeg(ns, scene_images, "cam"), info_msg(ns))
    out = b.outputs(ns)
    assert (out["change_mask"].height, out["change_mask"].width) == (H, W)
    ch = out["changes"]
    assert ch.map_keyframe_id == "map_cam@1000.000000000"
    # the detector finds whatever it finds on this scene: one change row per live object, then
    # one per unmatched keyframe object, indices into the two detection arrays
    n_live, n_key = len(out["detections"].detections), len(out["keyframe_detections"].detections)
    assert [c.live_index for c in ch.changes[:n_live]] == list(range(n_live))
    assert all(c.live_index == -1 and 0 <= c.keyframe_index < n_key for c in ch.changes[n_live:])
    assert ch.fundamental_source in (0, 2)  # no poses: estimated, or none when estimation fails
    # an image without its camera_info waits in the synchroniser (sync_timeout_s 5): deactivating
    # then drops it, counted as skipped inactive so that frames_in = frames_out + skipped still holds
    seen = int(b.diagnostics("/b").get("frames_in", 0))
    b.send(5_000 * 10**9 + 500_000_000, jpeg(5_000 * 10**9 + 500_000_000, scene_images, "cam"))
    b.wait(lambda: int(b.diagnostics("/b").get("frames_in", 0)) > seen, 10, "node b receiving the lone image")
    assert change(Transition.TRANSITION_DEACTIVATE) and state() == State.PRIMARY_STATE_INACTIVE
    d = b.wait(lambda: b.diagnostics("/b") if b.diagnostics("/b").get("state") == "inactive" else None, 10,
               "diagnostics of inactive node b")
    assert d["skipped_inactive"] == "1", sorted(d.items())
    assert int(d["frames_in"]) == int(d["frames_out"]) + int(d["skipped_total"]), d
    ns = 5_001 * 10**9
    b.send(ns, jpeg(ns, scene_images, "cam"), info_msg(ns))
    time.sleep(1.5)
    assert not b.by_stamp("changes", ns)  # inactive: no outputs
    assert change(Transition.TRANSITION_CLEANUP) and state() == State.PRIMARY_STATE_UNCONFIGURED
    assert procs["b"].poll() is None


def test_bad_parameter_file_is_refused_with_a_clear_message(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("change_node:\n  ros__parameters:\n    method: hungarian\n")
    out = subprocess.run([str(BIN / "change_node"), "--ros-args", "--params-file", str(bad)], env=ENV,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "method must be one of" in out.stderr and "hungarian" in out.stderr and "Traceback" not in out.stderr
    bad.write_text("change_node:\n  ros__parameters:\n    max_objects: 0\n")
    out = subprocess.run([str(BIN / "change_node"), "--ros-args", "--params-file", str(bad)], env=ENV,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "max_objects" in out.stderr and "Traceback" not in out.stderr


def test_a_map_bag_that_cannot_be_read_leaves_the_node_unconfigured_and_answering(nodes, tmp_path):
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import GetState

    peers, procs, tmp = nodes
    a = peers["a"]
    with open(tmp_path / "c.log", "w") as log:
        c = _start(["-r", "__ns:=/c", "-p", f"map_bag:={tmp_path / 'no_such_bag'}"], log)
        try:
            a.call(GetState, "/c/change_node/get_state", GetState.Request(), 90)  # the node answers
            a.wait(lambda: a.diagnostics("/c").get("state") == "unconfigured"
                   and "configure failed" in (tmp_path / "c.log").read_text(), 90, "node c's failed configure")
            st = a.call(GetState, "/c/change_node/get_state", GetState.Request(), 30).current_state.id
            assert st == State.PRIMARY_STATE_UNCONFIGURED and c.poll() is None
            assert "no_such_bag does not exist" in (tmp_path / "c.log").read_text()
        finally:
            _stop(c)


def test_a_truncated_map_bag_gives_the_keyframes_it_could_read(nodes, tmp_path):
    """Issue 17 item 10: the node's map-bag loader is the damage-tolerant reader; the log names the file
    and says what was used."""
    from objcd_ros.data.synth_bag import BagConfig, write_demo_bags

    peers, procs, tmp = nodes
    a = peers["a"]
    info = write_demo_bags(tmp_path / "demo", BagConfig(width=96, height=64, live_frames=12, seed=1,
                                                        keyframe_spacing=1.0))
    (f,) = Path(info["map"]).glob("*.mcap")
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with open(tmp_path / "d.log", "w") as log:
        d = _start(["-r", "__ns:=/d", "-p", f"map_bag:={info['map']}"], log)
        try:
            dg = a.wait(lambda: (lambda g: g if g.get("state") == "active" else None)(a.diagnostics("/d")), 120,
                        "node d active on a truncated map bag")
            held = int(dg["keyframes_held"])
            assert 0 < held < info["keyframes"]
            text = (tmp_path / "d.log").read_text()
            assert f"map bag {info['map']}: {held} of {held} keyframe images used" in text, text[-2000:]
            assert "the bag is damaged" in text and str(f) in text
        finally:
            _stop(d)
