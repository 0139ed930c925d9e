"""change_node's lifecycle and robustness, end to end: the node in its own process, real rclpy over Fast DDS.

Node L (namespace /l, autostart off, external detections, method nn) is driven through
its lifecycle services by the test's peer, in the order of the tests below:
invalid requests refused, configure-time parameters set while unconfigured, the first
frame racing its pose, a keyframe without camera_info / pose, the no-image warning,
parameters changed while frames flow, frames_out around a deactivate, latched keyframes
not encoded again on re-activation, a keyframe flood sharing the worker with live frames,
the skip summary, cleanup + configure again, and the shutdown transition ending the
process (exit 0). Then 20 SIGTERMs (exit 0 each) and ``--help``.
"""
from __future__ import annotations

import re
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros  # skipped when rclpy is missing: test/conftest.py

from objcd_ros.data.camera import camera_pose  # noqa: E402
from objcd_ros.pipeline import params as P  # noqa: E402
from test_change_node import (BIN, BOXES, ENV, KF1_NS, NAMES, T_KF1, Peer, _stamp, _start, dets_msg,  # noqa: E402
                              image_msg, info_msg, pose_msg, write_map_bag)

NS = "/l"


@pytest.fixture(scope="module")
def scene_images():
    from objcd_ros.geometry.synthetic import render, street_scene
    from test_change_node import H, K, W

    return render(street_scene(np.random.default_rng(3)), K, np.eye(4), (W, H))


@pytest.fixture(scope="module")
def node_l(tmp_path_factory, scene_images):
    tmp = tmp_path_factory.mktemp("lifecycle")
    write_map_bag(tmp / "map_bag", scene_images)
    params = tmp / "l.yaml"
    params.write_text(f"""/**:
  ros__parameters:
    autostart: false
    detection_source: external
    method: gmn            # set to nn through set_parameters while unconfigured (test 2)
    gamma: 0.0
    map_bag: {tmp / 'map_bag'}
    map_detections_topic: /map/camera/detections
    sync_tolerance_s: 0.0
    sync_timeout_s: 3.0
    queue_size: 4
    threads: 1
    keyframe_capacity: 20
    input_reliability: reliable
    input_depth: 20
    no_image_warn_s: 1.5
    diagnostics_period_s: 0.5
""")
    log = open(tmp / "l.log", "w")
    proc = _start(["-r", f"__ns:={NS}", "--params-file", str(params)], log)
    peer = Peer(NS)
    yield peer, proc, tmp
    peer.close()
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    log.close()


# ------------------------------------------------------------------ helpers
def _log(tmp) -> str:
    return (tmp / "l.log").read_text()


def _state(peer) -> int:
    from lifecycle_msgs.srv import GetState

    return peer.call(GetState, f"{NS}/change_node/get_state", GetState.Request(), 60).current_state.id


def _change(peer, tid: int = 0, label: str = "") -> bool:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    req = ChangeState.Request(transition=Transition(id=tid, label=label))
    return peer.call(ChangeState, f"{NS}/change_node/change_state", req, 120).success


def _set(peer, **kw):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    req = SetParameters.Request()
    for k, v in kw.items():
        if isinstance(v, bool):
            pv = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=v)
        elif isinstance(v, int):
            pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=v)
        elif isinstance(v, float):
            pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=v)
        else:
            pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=v)
        req.parameters.append(Parameter(name=k, value=pv))
    return peer.call(SetParameters, f"{NS}/change_node/set_parameters", req).results


def _diag(peer) -> dict:
    return peer.diagnostics(NS)


def _wait_diag(peer, pred, timeout=30.0, what=""):
    seen = {}

    def ok():
        d = seen["d"] = _diag(peer)
        return d if d and pred(d) else None
    return peer.wait(ok, timeout, lambda: f"{what}: {seen.get('d')}")


def _live(peer, ns, pose=T_KF1, boxes=BOXES, names=NAMES):
    peer.send(ns, image_msg(ns, _live.img), info_msg(ns), pose_msg(ns, pose), dets_msg(ns, boxes, names))


class _Flow:
    """Live frames from ``base`` on every ``period`` s in a thread, until stopped; ``outputs()``
    counts the /changes received with stamps from ``base`` on."""

    def __init__(self, peer, base: int, period: float) -> None:
        self.peer, self.base, self.period = peer, base, period
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run)
        self.thread.start()

    def _run(self) -> None:
        k = 0
        while not self.stop.is_set():
            _live(self.peer, self.base + k)
            k += 1
            time.sleep(self.period)

    def outputs(self) -> int:
        with self.peer.lock:
            return sum(1 for m in self.peer.got.get("changes", []) if _stamp(m) >= self.base)

    def end(self) -> None:
        self.stop.set()
        self.thread.join()


def _settled(d) -> bool:
    return int(d["frames_in"]) == int(d["frames_out"]) + int(d["skipped_total"])


# ------------------------------------------------------------------ the lifecycle, in order
def test_1_invalid_lifecycle_requests_are_refused_with_a_reason_and_the_node_lives(node_l):
    from lifecycle_msgs.msg import State, Transition

    peer, proc, tmp = node_l
    assert _state(peer) == State.PRIMARY_STATE_UNCONFIGURED, _log(tmp)
    assert not _change(peer, Transition.TRANSITION_ACTIVATE)  # activate while unconfigured
    assert not _change(peer, Transition.TRANSITION_DEACTIVATE)
    assert not _change(peer, label="activate")
    assert not _change(peer, 99)  # no such transition at all
    time.sleep(0.5)
    assert proc.poll() is None, _log(tmp)
    assert _state(peer) == State.PRIMARY_STATE_UNCONFIGURED
    log = _log(tmp)
    assert log.count("refused lifecycle request") >= 4 and "not possible in state unconfigured" in log, log
    assert "Traceback" not in log


def test_2_configure_time_parameters_are_set_while_unconfigured_and_applied_at_configure(node_l, scene_images):
    from lifecycle_msgs.msg import State, Transition

    peer, proc, tmp = node_l
    r = _set(peer, method="nn", keyframe_capacity=20)
    assert all(x.successful for x in r), [x.reason for x in r]
    assert _change(peer, Transition.TRANSITION_CONFIGURE), _log(tmp)
    assert "method nn" in _log(tmp)  # the value set while unconfigured is what configure used
    assert _state(peer) == State.PRIMARY_STATE_INACTIVE
    r = _set(peer, queue_size=4)  # inactive: accepted too (applied at the next configure)
    assert r[0].successful
    _live.img = scene_images
    assert _change(peer, Transition.TRANSITION_ACTIVATE)
    r = _set(peer, method="gmn")  # active: refused, and says when it can be set
    assert not r[0].successful and "unconfigured or inactive" in r[0].reason


def test_3_the_first_frame_waits_for_its_first_pose_and_camera_info(node_l):
    peer, proc, tmp = node_l
    peer.wait(lambda: peer.pub["image"].get_subscription_count() > 0 and peer.pub["pose"].get_subscription_count() > 0,
              30, "node l's subscriptions")
    ns = 10_000 * 10**9
    # the image first, its detections next, the pose and camera_info 0.4 s later: without the
    # grace wait it would be compared at once, with no pose, no K and no F
    peer.pub["image"].publish(image_msg(ns, _live.img))
    peer.pub["detections"].publish(dets_msg(ns, BOXES, NAMES))
    time.sleep(0.4)
    peer.pub["pose"].publish(pose_msg(ns, camera_pose(0.5, 0, 1.5)))
    peer.pub["camera_info"].publish(info_msg(ns))
    ch = peer.outputs(ns, ("changes",), 60)["changes"]
    assert ch.fundamental_source == 1  # F from the two poses and K: the companions were waited for
    d = _wait_diag(peer, lambda d: int(d["frames_out"]) >= 1, 10, "frames_out")
    assert d.get("missing_pose", "0") == "0" and d.get("missing_camera_info", "0") == "0"


def test_4_a_keyframe_without_camera_info_or_pose_is_counted_and_logged(node_l):
    peer, proc, tmp = node_l
    ns = KF1_NS + 7
    peer.pub["kf_detections"].publish(dets_msg(ns, BOXES[:2], NAMES[:2], "map_cam"))
    time.sleep(0.05)
    peer.pub["kf_image"].publish(image_msg(ns, _live.img, "map_cam"))
    d = _wait_diag(peer, lambda d: d.get("keyframes_without_pose") == "1" and d["keyframes_held"] == "2", 30,
                   "keyframe counted and held")
    assert d["keyframes_without_camera_info"] == "1"
    assert "has no camera_info and no pose" in _log(tmp)


def test_5_no_image_for_a_while_is_a_warning_in_the_log_and_diagnostics(node_l):
    peer, proc, tmp = node_l
    time.sleep(2.0)  # no_image_warn_s 1.5

    def warned():
        with peer.lock:
            for arr in reversed(peer.got.get("diagnostics", [])[-5:]):
                for st in arr.status:
                    if st.hardware_id == f"{NS}/change_node" and "no image on /l/camera/image_raw" in st.message:
                        return st
        return None
    st = peer.wait(warned, 10, "the no-image diagnostics")
    from diagnostic_msgs.msg import DiagnosticStatus

    assert st.level == DiagnosticStatus.WARN
    assert "no image on /l/camera/image_raw" in _log(tmp)


def test_6_parameters_changed_while_frames_flow(node_l):
    peer, proc, tmp = node_l
    base = 11_000 * 10**9
    out_before = int(_wait_diag(peer, _settled, 30, "settled")["frames_out"])
    done = threading.Event()

    def flow():
        for k in range(30):
            _live(peer, base + k)
            time.sleep(0.1)
        done.set()
    t = threading.Thread(target=flow)
    t.start()
    results = []
    k = 0
    while not done.is_set():
        results += _set(peer, gamma=[0.0, 0.4][k % 2], score_threshold=[0.3, 0.6][k % 2], max_objects=[50, 3][k % 2],
                        keyframe_max_distance_m=[10.0, 20.0][k % 2], epipolar_mu=[2.0, 0.0][k % 2])
        k += 1
        time.sleep(0.15)
    t.join()
    assert k >= 3 and all(r.successful for r in results)  # several changes, all while the frames flowed
    _set(peer, gamma=0.0, max_objects=50)
    d = _wait_diag(peer, lambda d: _settled(d) and int(d["frames_in"]) >= 31, 60, "frames accounted for")
    assert d["skipped_model_error"] == "0" and proc.poll() is None
    got = [n for n in range(30) if peer.by_stamp("changes", base + n)]
    assert len(got) == int(d["frames_out"]) - out_before  # every frame of the flow that was counted out arrived


def test_7_frames_out_counts_only_what_was_published_around_a_deactivate(node_l):
    from lifecycle_msgs.msg import Transition

    peer, proc, tmp = node_l
    flow = _Flow(peer, 12_000 * 10**9, 0.08)
    peer.wait(lambda: flow.outputs() >= 2, 60, "frames flowing")
    assert _change(peer, Transition.TRANSITION_DEACTIVATE)
    time.sleep(1.0)
    flow.end()
    d = _wait_diag(peer, lambda d: d["state"] == "inactive" and _settled(d), 30, "settled after deactivate")
    time.sleep(1.0)  # anything still on its way has arrived
    with peer.lock:
        received = len({_stamp(m) for m in peer.got.get("changes", [])})
    assert received == int(_diag(peer)["frames_out"]), (received, d)


def test_8_latched_keyframes_are_not_encoded_again_on_reactivation(node_l):
    from lifecycle_msgs.msg import Transition

    peer, proc, tmp = node_l
    before = _diag(peer)
    assert _change(peer, Transition.TRANSITION_ACTIVATE)
    d = _wait_diag(peer, lambda d: int(d["keyframes_reused"]) >= 1, 30, "the latched keyframe delivered again")
    assert d["keyframes_encoded"] == before["keyframes_encoded"] and d["keyframes_held"] == before["keyframes_held"]


def test_9_a_keyframe_flood_shares_the_worker_with_live_frames_and_its_queue_is_bounded(node_l):
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import Image
    from vision_msgs.msg import Detection2DArray

    peer, proc, tmp = node_l
    latched = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    img_pub = peer.node.create_publisher(Image, f"{NS}/keyframe/image", latched)
    det_pub = peer.node.create_publisher(Detection2DArray, f"{NS}/keyframe/external_detections", latched)
    peer.wait(lambda: img_pub.get_subscription_count() > 0, 30, "keyframe subscription")
    n_flood = 40
    for k in range(n_flood):  # 40 distinct keyframes (capacity 20), all at once
        ns = 20_000 * 10**9 + k
        det_pub.publish(dets_msg(ns, BOXES, NAMES, "flood"))
    for k in range(n_flood):
        ns = 20_000 * 10**9 + k
        img = _live.img.copy()
        img[0, 0, 0] = k  # distinct content
        img_pub.publish(image_msg(ns, img, "flood"))
    peer.wait(lambda: int(_diag(peer).get("keyframes_waiting", 0)) > 0, 30, "keyframes waiting")
    flow = _Flow(peer, 13_000 * 10**9, 0.3)
    try:
        peer.wait(lambda: flow.outputs() >= 1, 120, "a live output during the flood")
        waiting_at_output = int(_diag(peer)["keyframes_waiting"])
    finally:
        flow.end()
    seen_max = [0]

    def drained():
        d = _diag(peer)
        seen_max[0] = max(seen_max[0], int(d.get("keyframes_waiting", 0)))
        return d if d.get("keyframes_waiting") == "0" else None
    d = peer.wait(drained, 240, "the flood encoded")
    assert waiting_at_output > 0  # a live frame was served while keyframes still waited
    assert seen_max[0] <= 20  # bounded by keyframe_capacity
    # held: the newest 20 (capacity); beyond the node's queue the oldest waiting ones are counted
    # (keyframes_queue_dropped); beyond the subscription's KEEP_LAST depth (keyframe_capacity) DDS
    # itself may drop some before the node sees them (docs/node.md)
    last = f"keyframe flood@20000.{n_flood - 1:09d}"  # the newest one: encoded and held
    peer.wait(lambda: last in _log(tmp), 60, f"'{last}' in the log")
    d = _wait_diag(peer, lambda d: d["keyframes_held"] == "20", 10, "20 keyframes held")
    assert int(d["keyframes_evicted"]) >= 1
    peer.node.destroy_publisher(img_pub)
    peer.node.destroy_publisher(det_pub)


def test_10_every_skip_is_in_a_per_reason_summary(node_l):
    peer, proc, tmp = node_l
    start = len(_log(tmp))
    for k in range(3):
        ns = 14_000 * 10**9 + k
        m = image_msg(ns, _live.img)
        m.step = 100  # bad_image
        peer.send(ns, m, info_msg(ns), pose_msg(ns, T_KF1), dets_msg(ns, BOXES, NAMES))
        time.sleep(0.2)
    def summarised() -> int:  # bad_image skips in the summaries since the frames were sent (they may
        # straddle two summary periods)
        return sum(int(n) for n in re.findall(r"frames skipped in the last \d+ s: [^\n]*?bad_image (\d+)",
                                              _log(tmp)[start:]))

    peer.wait(lambda: summarised() >= 3, 40, lambda: "the skip summary: " + _log(tmp)[-2000:])


def test_11_cleanup_then_configure_again_with_new_configure_time_parameters(node_l):
    from lifecycle_msgs.msg import State, Transition

    peer, proc, tmp = node_l
    assert _change(peer, Transition.TRANSITION_DEACTIVATE) and _change(peer, Transition.TRANSITION_CLEANUP)
    assert _state(peer) == State.PRIMARY_STATE_UNCONFIGURED
    assert all(r.successful for r in _set(peer, method="gmn", keyframe_capacity=3, use_pose=False))
    assert _change(peer, Transition.TRANSITION_CONFIGURE) and _change(peer, Transition.TRANSITION_ACTIVATE)
    assert "method gmn" in _log(tmp).rsplit("parameters changed", 1)[-1]
    d = _wait_diag(peer, lambda d: d["state"] == "active" and int(d["keyframes_held"]) >= 1, 120, "reconfigured")
    assert int(d["keyframes_held"]) <= 3  # the new capacity
    ns = 15_000 * 10**9
    _live(peer, ns)
    ch = peer.outputs(ns, ("changes",), 60)["changes"]
    assert ch.fundamental_source != 1  # use_pose false now: no pose-based F


def test_12_the_shutdown_transition_ends_the_process_with_exit_code_0(node_l):
    from lifecycle_msgs.msg import Transition

    peer, proc, tmp = node_l
    assert _change(peer, Transition.TRANSITION_ACTIVE_SHUTDOWN)
    assert proc.wait(timeout=30) == 0
    log = _log(tmp)
    assert "shutdown: the process ends" in log and "frames in total" in log and "Traceback" not in log


# ------------------------------------------------------------------ signals and --help
def _answers(peer, srv, name, timeout=180.0):
    """Call until answered: a response sent before the server matched the new client's reader is lost
    (a known DDS service race that shows under load), so each try gets 15 s."""
    end = time.monotonic() + timeout
    while True:
        try:
            return peer.call(srv, name, srv.Request(), 15)
        except AssertionError:
            if time.monotonic() > end:
                raise


def test_20_sigterms_end_the_node_with_exit_code_0_every_time(tmp_path):
    from lifecycle_msgs.srv import GetState

    peer = Peer("/sig")
    codes, logs = [], []
    try:
        for rnd in range(5):  # 4 nodes a round; round 0 autostarts (model loading, worker, timers)
            procs = []
            for i in range(4):
                f = open(tmp_path / f"s{rnd}{i}.log", "w")
                args = ["-r", f"__ns:=/sig{rnd}{i}", "-p", "threads:=1", "-p", "diagnostics_period_s:=0.05"]
                if rnd > 0:
                    args += ["-p", "autostart:=false"]
                procs.append((_start(args, f), f, f"/sig{rnd}{i}", tmp_path / f"s{rnd}{i}.log"))
            for k, (p, f, ns, _) in enumerate(procs):
                _answers(peer, GetState, f"{ns}/change_node/get_state")  # up and spinning
                if rnd == 0 and k % 2:
                    peer.wait(lambda ns=ns: peer.diagnostics(ns).get("state") == "active", 120, f"{ns} active")
                time.sleep(0.1 * k)
                p.send_signal(signal.SIGTERM)
            for p, f, ns, path in procs:
                codes.append(p.wait(timeout=60))
                f.close()
                logs.append(path.read_text())
    finally:
        peer.close()
    assert codes == [0] * 20, codes
    assert not any("Traceback" in t or "RCLError" in t for t in logs)


def test_help_prints_the_usage_and_starts_no_node():
    out = subprocess.run([str(BIN / "change_node"), "--help"], env=ENV, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stderr == ""
    for name, p in P.PARAMS.items():  # every parameter, with its default and range (* = run time)
        assert f"{'*' if p.runtime else ' '}{name} " in out.stdout, name
    assert "[0.0, 1.0] or -1" in out.stdout and "camera/image_raw" in out.stdout and "/diagnostics" in out.stdout
    assert "[INFO]" not in out.stdout  # rclpy was never initialised: no node, no log
