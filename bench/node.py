"""Benchmark: change_node latency and throughput at 640x360, against the same pipeline in-process.

Default model (``load_model("")``: the shipped one, or the seeded untrained stand-in),
one cached keyframe, live frames with F from poses and with F estimated. The score
threshold is 0 and ``--objects`` (default 20, a street scene's count) caps each view,
so the object count does not depend on what the detector happens to find (with the
shipped model: 17 live / 15 keyframe objects on this scene). Figures: docs/node.md.

  in-process: ``ChangePipeline.process(frame)`` on numpy frames (the baseline);
              also the whole path: message -> Frame -> process -> output messages
  node:       change_node in its own process (entry point, Fast DDS, localhost, reliable
              input QoS; --dds tuned (default): LARGE_DATA transports + a 50 ms writer
              heartbeat, see docs/node.md "Large images over Fast DDS"); the
              bench publishes camera_info (+ pose) + image and waits for `changes` of
              that stamp: latency = receive time - publish time, closed loop (one frame
              in flight), throughput = frames / elapsed. debug_image is not subscribed.
Reported: p50 / p95 latency (ms), throughput (frames/s), node / in-process p50 ratio,
and where the in-process time goes (pipeline stages). Same torch thread count both sides.

    PYTHONPATH=. python bench/node.py [--frames 15] [--threads 1] [--objects 20] [--model M.safetensors]
"""
from __future__ import annotations

import argparse
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

W, H = 640, 360
ROOT = Path(__file__).resolve().parents[1]


def _scene():
    from objcd_ros.geometry.synthetic import intrinsics, render, street_scene

    scene = street_scene(np.random.default_rng(0), n_boxes=10)
    K = intrinsics(W, H, 70.0)
    # synthetic.render takes scene(camera-0)-to-camera transforms; poses are T_map_cam with map = camera 0
    T_kf = np.eye(4)
    lives = []
    for i in range(3):
        T_cam0_live = np.eye(4)  # live camera pose in the camera-0 (= map) optical frame
        yaw = np.radians(3.0 + 2.0 * i)
        T_cam0_live[:3, :3] = [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
        T_cam0_live[:3, 3] = [0.4 + 0.2 * i, 0.0, 0.5 + 0.3 * i]
        img = render(scene, K, np.linalg.inv(T_cam0_live), (W, H))
        lives.append((img, T_cam0_live))
    return K, render(scene, K, T_kf, (W, H)), T_kf, lives


def _header(ns, frame):
    from std_msgs.msg import Header

    h = Header(frame_id=frame)
    h.stamp.sec, h.stamp.nanosec = ns // 10**9, ns % 10**9
    return h


def image_msg(ns, bgr, frame="cam"):
    from sensor_msgs.msg import Image

    m = Image(header=_header(ns, frame), height=bgr.shape[0], width=bgr.shape[1], encoding="bgr8",
              step=bgr.shape[1] * 3)
    m.data = np.ascontiguousarray(bgr).tobytes()
    return m


def info_msg(ns, K, frame="cam"):
    from sensor_msgs.msg import CameraInfo

    m = CameraInfo(header=_header(ns, frame), width=W, height=H)
    m.k = [float(v) for v in K.reshape(9)]
    return m


def pose_msg(ns, T):
    from geometry_msgs.msg import PoseStamped
    from scipy.spatial.transform import Rotation

    m = PoseStamped(header=_header(ns, "map"))
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in T[:3, 3])
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = (float(v) for v in q)
    return m


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def _summary(lat_ms, elapsed_s):
    return {"p50": _pct(lat_ms, 0.5), "p95": _pct(lat_ms, 0.95), "fps": len(lat_ms) / elapsed_s}


def in_process(args, K, kf_img, T_kf, lives):
    import torch

    from objcd_ros.pipeline import ChangePipeline, Frame, load_model
    from objcd_ros.pipeline import messages
    from objcd_ros.ros import convert

    torch.set_num_threads(args.threads)
    lm = load_model(args.model, warn=lambda m: print(f"note: {m}", file=sys.stderr))
    pipe = ChangePipeline(lm.model)
    pipe.set_thresholds(score_threshold=0.0, max_objects=args.objects)
    pipe.add_keyframe(Frame(1, "map_cam", kf_img, K, T_kf))
    c = lm.model.cfg
    out = {"model": f"{lm.source} (detector input {c.min_size}-{c.max_size} px, RPN proposals "
                    f"{c.rpn_post_nms_test or 'default'})"}
    for mode in ("estimated", "poses"):
        lat, full, stages = [], [], []
        t_start = None
        for i in range(args.frames + args.warmup):
            img, T = lives[i % len(lives)]
            pose = T if mode == "poses" else None
            if i == args.warmup:
                t_start = time.perf_counter()
            t0 = time.perf_counter()
            res = pipe.process(Frame(10 + i, "cam", img, K, pose))
            t1 = time.perf_counter()
            # the whole in-process path: messages in, messages out
            msgs = (image_msg(10 + i, img), info_msg(10 + i, K), pose_msg(10 + i, T) if pose is not None else None)
            t2 = time.perf_counter()
            frame = messages.frame_from_msgs(*msgs)
            res2 = pipe.process(frame)
            convert.result_msgs(res2)
            t3 = time.perf_counter()
            assert res.ok and res2.ok, (res, res2)
            if i >= args.warmup:
                lat.append((t1 - t0) * 1e3)
                full.append((t3 - t2) * 1e3)
                stages.append(res.timings_ms)
        elapsed = sum(lat) / 1e3
        s = _summary(lat, elapsed)
        s["full_p50"] = _pct(full, 0.5)
        s["stages"] = {k: statistics.median(t.get(k, 0.0) for t in stages) for k in stages[-1]}
        s["f_source"] = res.f_source.name
        s["objects"] = (len(res.change.live), len(res.change.keyframe))
        out[mode] = s
    pipe.close()
    return out


def node(args, K, kf_img, T_kf, lives, mode):
    """One phase (F ``mode``) against a freshly started node, so its own latency split is this phase's."""
    import rclpy
    import rclpy.executors
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from geometry_msgs.msg import PoseStamped
    from diagnostic_msgs.msg import DiagnosticArray

    from objcd_msgs.msg import ObjectChangeArray

    domain = random.randint(120, 200)
    dds = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    if args.dds == "tuned":
        dds["FASTDDS_BUILTIN_TRANSPORTS"] = "LARGE_DATA"
        dds["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(ROOT / "config" / "fastdds_large_images.xml")
    else:
        for k in ("FASTDDS_BUILTIN_TRANSPORTS", "FASTRTPS_DEFAULT_PROFILES_FILE"):
            os.environ.pop(k, None)
    os.environ.update(dds)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), OMP_NUM_THREADS=str(args.threads))
    exe = Path(sys.executable).parent / "change_node"
    proc = subprocess.Popen([str(exe), "--ros-args", "-p", "score_threshold:=0.0", "-p", f"max_objects:={args.objects}",
                             "-p", f"threads:={args.threads}", "-p", "sync_tolerance_s:=0.0",
                             *(["-p", f"model_path:={args.model}"] if args.model else []),
                             # reliable input: 640x360 bgr8 (691 kB) under best effort lost frames here
                             "-p", "input_reliability:=reliable"],
                            env=env, stdout=subprocess.DEVNULL, stderr=(log := tempfile.TemporaryFile("w+")), text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    n = rclpy.create_node("bench_peer", context=ctx)
    rel = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    from objcd_ros.ros.topics import LIVE_TOPICS

    pubs = {k: n.create_publisher(t, LIVE_TOPICS[k], rel) for k, t in (("image", Image), ("camera_info", CameraInfo),
                                                                       ("pose", PoseStamped))}
    kf_pubs = {k: n.create_publisher(t, "keyframe/" + k, latched)
               for k, t in (("image", Image), ("camera_info", CameraInfo), ("pose", PoseStamped))}
    got, diag = {}, {}
    cv = threading.Condition()

    def on_changes(msg):
        with cv:
            got[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = time.perf_counter()
            cv.notify_all()

    def on_diag(msg):
        for st in msg.status:
            if st.hardware_id == "/change_node":
                diag.update({kv.key: kv.value for kv in st.values})

    n.create_subscription(ObjectChangeArray, "changes", on_changes, rel)
    n.create_subscription(DiagnosticArray, "/diagnostics", on_diag, rel)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(n)
    threading.Thread(target=ex.spin, daemon=True).start()
    try:
        kf_pubs["camera_info"].publish(info_msg(1, K, "map_cam"))
        kf_pubs["pose"].publish(pose_msg(1, T_kf))
        time.sleep(0.05)
        kf_pubs["image"].publish(image_msg(1, kf_img, "map_cam"))
        end = time.monotonic() + 180
        while time.monotonic() < end and not (diag.get("keyframes_held") == "1" and diag.get("state") == "active"
                                                and pubs["image"].get_subscription_count() > 0):
            if proc.poll() is not None:
                log.seek(0)
                raise RuntimeError(f"change_node exited: {log.read()[-2000:]}")
            time.sleep(0.1)
        if diag.get("keyframes_held") != "1":
            raise RuntimeError(f"node not ready: {diag}")
        out = {}
        stamp = 100
        for mode in (mode,):
            lat = []
            t_start = None
            for i in range(args.frames + args.warmup):
                img, T = lives[i % len(lives)]
                stamp += 1
                ns = stamp * 10**9
                msgs = (image_msg(ns, img), info_msg(ns, K), pose_msg(ns, T))
                if i == args.warmup:
                    t_start = time.perf_counter()
                pubs["camera_info"].publish(msgs[1])
                if mode == "poses":
                    pubs["pose"].publish(msgs[2])
                t0 = time.perf_counter()
                pubs["image"].publish(msgs[0])
                with cv:
                    if not cv.wait_for(lambda: ns in got, timeout=60):
                        raise RuntimeError(f"no output for frame {i} ({mode}); diagnostics {diag}")
                if i >= args.warmup:
                    lat.append((got[ns] - t0) * 1e3)
            s = _summary(lat, time.perf_counter() - t_start)
            time.sleep(1.2)  # one diagnostics period: the node's own split of this phase's latency
            s["node_parts"] = {k: diag.get(k) for k in ("latency_sync_p50_ms", "latency_queue_p50_ms",
                                                        "latency_work_p50_ms")}
            s["missing"] = {k: v for k, v in diag.items() if k.startswith("missing_")}
            s["f_source_node"] = diag.get("f_source")
            out = s
        return out
    finally:
        ex.shutdown()
        n.destroy_node()
        rclpy.try_shutdown(context=ctx)
        proc.send_signal(2)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--objects", type=int, default=20)
    ap.add_argument("--model", default="", help="model .safetensors (its .yaml beside it) for both sides "
                    "(default: the shipped model), e.g. the shipped weights with another input size")
    ap.add_argument("--dds", choices=("tuned", "default"), default="tuned",
                    help="Fast DDS settings of the node and the bench peer: tuned = FASTDDS_BUILTIN_TRANSPORTS="
                         "LARGE_DATA + config/fastdds_large_images.xml (50 ms heartbeat); default = Fast DDS' own. "
                         "With the defaults, small camera_info / pose samples sent next to 691 kB images were "
                         "lost here and repaired only at the 3 s heartbeat")
    args = ap.parse_args()
    K, kf_img, T_kf, lives = _scene()
    ip = in_process(args, K, kf_img, T_kf, lives)
    nd = {m: node(args, K, kf_img, T_kf, lives, m) for m in ("poses", "estimated")}
    print(f"model: {ip['model']}; {W}x{H}; torch threads {args.threads}; score threshold 0, <= {args.objects} "
          f"objects per view; {args.frames} frames after {args.warmup} warm-ups; Fast DDS settings "
          f"{args.dds}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    goals = {"poses": 150.0, "estimated": 200.0}
    for mode in ("poses", "estimated"):
        a, b = ip[mode], nd[mode]
        ratio = b["p50"] / a["p50"]
        print(f"\nF {mode} (in-process F source {a['f_source']}, objects live/keyframe {a['objects']})")
        print(f"  in-process pipeline: p50 {a['p50']:.0f} ms  p95 {a['p95']:.0f} ms  {a['fps']:.2f} frames/s "
              f"(messages in + out: p50 {a['full_p50']:.0f} ms)")
        print(f"  node (DDS, own process): p50 {b['p50']:.0f} ms  p95 {b['p95']:.0f} ms  {b['fps']:.2f} frames/s")
        parts = {k.replace("latency_", "").replace("_p50_ms", ""): float(v) for k, v in b["node_parts"].items()}
        work_ratio = parts["work"] / a["p50"]
        print(f"  node's own split, image arrival -> outputs published (p50 ms): {parts}; last F source "
              f"{b['f_source_node']}; companions missing: {b['missing'] or 'none'}")
        print(f"  node / in-process p50 ratio: {ratio:.2f} end to end (goal <= 1.10: "
              f"{'met' if ratio <= 1.10 else 'NOT met'}); node work alone {work_ratio:.2f}")
        print(f"  goal p50 <= {goals[mode]:.0f} ms: {'met' if b['p50'] <= goals[mode] else 'NOT met'}")
        print("  in-process stages (median ms): " + ", ".join(f"{k} {v:.0f}" for k, v in a["stages"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
