"""Benchmark: live output while a flood of latched keyframes arrives (issue 17 item 4).

change_node in its own process (shipped model, one torch thread, keyframe_capacity
--capacity); the bench publishes live frames (camera_info + pose + image, 640x360) at
--rate Hz and records when each one's `changes` arrives. Phase 1 (baseline): live frames
only. Phase 2: --flood distinct latched 640x360 keyframes published at once on
keyframe/image, live frames continuing. Reported: the largest gap between consecutive
live outputs in each phase and their ratio (flood / baseline), the live outputs during
the flood, and the node's keyframe counters (encoded, reused, queue drops, held).

    PYTHONPATH=. python bench/keyframe_flood.py [--flood 600] [--capacity 200] [--seconds 60]
"""
from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from node import W, H, _scene, image_msg, info_msg, pose_msg  # noqa: E402


def _gaps(times: list) -> float:
    return max((b - a for a, b in zip(times, times[1:])), default=float("inf"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flood", type=int, default=600, help="latched keyframes published at once")
    ap.add_argument("--capacity", type=int, default=200, help="the node's keyframe_capacity")
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each phase, s")
    ap.add_argument("--rate", type=float, default=2.0, help="live frames per second")
    args = ap.parse_args()
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from geometry_msgs.msg import PoseStamped

    from objcd_msgs.msg import ObjectChangeArray
    from objcd_ros.ros.topics import KEYFRAME_TOPICS, LIVE_TOPICS

    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(120, 200)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1")
    node = subprocess.Popen([str(Path(sys.executable).parent / "change_node"), "--ros-args", "-p", "threads:=1",
                             "-p", f"keyframe_capacity:={args.capacity}", "-p", "input_reliability:=reliable",
                             "-p", "diagnostics_period_s:=0.5"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    n = rclpy.create_node("flood_bench", context=ctx)
    rel = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=min(1000, args.flood + 1), reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {k: n.create_publisher(t, LIVE_TOPICS[k], rel) for k, t in
            (("image", Image), ("camera_info", CameraInfo), ("pose", PoseStamped))}
    kf_pubs = {k: n.create_publisher(t, KEYFRAME_TOPICS[k], latched) for k, t in
               (("image", Image), ("camera_info", CameraInfo), ("pose", PoseStamped))}
    out_t, diag, lock = [], {}, threading.Lock()
    n.create_subscription(ObjectChangeArray, "changes", lambda m: out_t.append(time.monotonic()), rel)

    def on_diag(arr):
        for st in arr.status:
            if st.hardware_id == "/change_node":
                with lock:
                    diag.update({kv.key: kv.value for kv in st.values})
    n.create_subscription(DiagnosticArray, "/diagnostics", on_diag, rel)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(n)
    threading.Thread(target=ex.spin, daemon=True).start()
    K, kf_img, T_kf, lives = _scene()
    try:
        kf_pubs["camera_info"].publish(info_msg(1, K, "map_cam"))
        kf_pubs["pose"].publish(pose_msg(1, T_kf))
        kf_pubs["image"].publish(image_msg(1, kf_img, "map_cam"))
        while diag.get("keyframes_held", "0") == "0":
            time.sleep(0.5)
        k = [10**12]

        def phase(seconds: float) -> list:
            start = len(out_t)
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                img, T = lives[k[0] % len(lives)]
                ns = k[0]
                pubs["camera_info"].publish(info_msg(ns, K))
                pubs["pose"].publish(pose_msg(ns, T))
                pubs["image"].publish(image_msg(ns, img))
                k[0] += 1
                time.sleep(1.0 / args.rate)
            return out_t[start:]
        base = phase(args.seconds)
        t_flood = time.monotonic()
        for i in range(args.flood):
            ns = 2 * 10**9 + i
            img = kf_img.copy()
            img[0, i % W, 0] = i % 251  # distinct content
            kf_pubs["camera_info"].publish(info_msg(ns, K, "map_cam"))
            kf_pubs["pose"].publish(pose_msg(ns, T_kf))
            kf_pubs["image"].publish(image_msg(ns, img, "map_cam"))
        flood = phase(args.seconds)
        with lock:
            d = dict(diag)
        print(f"baseline: {len(base)} live outputs in {args.seconds:.0f} s, largest gap {_gaps(base):.1f} s")
        print(f"flood of {args.flood} keyframes (published in {time.monotonic() - t_flood - args.seconds:.1f} s): "
              f"{len(flood)} live outputs in the next {args.seconds:.0f} s, largest gap {_gaps(flood):.1f} s, "
              f"first after {(flood[0] - t_flood) if flood else float('inf'):.1f} s")
        print(f"gap ratio flood / baseline: {_gaps(flood) / max(_gaps(base), 1e-9):.2f}")
        print("node: " + ", ".join(f"{key} {d.get(key)}" for key in (
            "keyframes_encoded", "keyframes_reused", "keyframes_queue_dropped", "keyframes_waiting",
            "keyframes_held", "keyframes_evicted", "keyframes_memory_mb")))
    finally:
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
        node.terminate()
        node.wait(timeout=60)
    return 0


if __name__ == "__main__":
    sys.exit(main())
