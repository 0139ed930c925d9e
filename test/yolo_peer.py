"""A stand-in for a yolo_ros / Isaac ROS detector node, in its own process (run as a script).

    python yolo_peer.py NAMESPACE START_SEC

Publishes, like a COCO-80 detector would, ``vision_msgs/Detection2DArray`` whose
``hypothesis.class_id`` is a COCO index ("2", "0", ...) or a COCO name ("car"), beside a
640x360 camera image with the same stamp: a latched keyframe on keyframe/* (again every 5 s), and a
live frame every 0.5 s (stamps START_SEC + 0.5 k) for up to 90 s. The keyframe and the
live frame are the same rendered street; the boxes are in ``KEYFRAME`` and ``LIVE``.
"""
from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import Image
from vision_msgs.msg import Detection2D, Detection2DArray, ObjectHypothesisWithPose

from objcd_ros.geometry.synthetic import intrinsics, render, street_scene

W, H = 640, 360
A, B, C, D, E = [60, 120, 200, 300], [260, 100, 330, 280], [400, 60, 470, 130], [500, 20, 600, 60], [480, 200, 560, 300]
KEYFRAME = [("2", A), ("0", B), ("11", C), ("4", D)]  # car, person, stop sign, airplane (not in the class map)
LIVE = [("car", A), ("0", B), ("13", E), ("4", D)]  # car (by name), person, bench (new), airplane


def image() -> np.ndarray:
    return render(street_scene(np.random.default_rng(7)), intrinsics(W, H, 70.0), np.eye(4), (W, H))


def _stamp(msg, ns: int, frame: str) -> None:
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 10**9, ns % 10**9


def image_msg(bgr: np.ndarray, ns: int, frame: str) -> Image:
    m = Image(height=H, width=W, encoding="bgr8", step=W * 3)
    _stamp(m, ns, frame)
    m.data = np.ascontiguousarray(bgr).tobytes()
    return m


def dets_msg(dets, ns: int, frame: str) -> Detection2DArray:
    arr = Detection2DArray()
    _stamp(arr, ns, frame)
    for k, (cid, b) in enumerate(dets):
        d = Detection2D(header=arr.header, id=f"track-{k}")  # a tracker's id: not used by change_node
        d.bbox.center.position.x, d.bbox.center.position.y = (b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0
        d.bbox.size_x, d.bbox.size_y = float(b[2] - b[0]), float(b[3] - b[1])
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id, h.hypothesis.score = cid, 0.9
        d.results = [h]
        arr.detections.append(d)
    return arr


def main(ns: str, start_sec: int) -> None:
    rclpy.init()
    node = rclpy.create_node("yolo_stand_in")
    rel = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    pub = node.create_publisher
    kf_img, kf_det = pub(Image, f"{ns}/keyframe/image", latched), pub(Detection2DArray, f"{ns}/keyframe/external_detections", latched)
    img, det = pub(Image, f"{ns}/camera/image_raw", rel), pub(Detection2DArray, f"{ns}/camera/detections", rel)
    bgr = image()
    kf_ns = (start_sec - 10) * 10**9
    end = time.monotonic() + 90
    k = 0
    while rclpy.ok() and time.monotonic() < end:
        if k % 10 == 0:  # the latched keyframe again every 5 s (same stamp: the node replaces it), in case
            kf_det.publish(dets_msg(KEYFRAME, kf_ns, "map_cam"))  # a late subscriber got one half only
            time.sleep(0.1)
            kf_img.publish(image_msg(bgr, kf_ns, "map_cam"))
        ns_k = start_sec * 10**9 + k * 500_000_000
        det.publish(dets_msg(LIVE, ns_k, "cam"))
        time.sleep(0.05)
        img.publish(image_msg(bgr, ns_k, "cam"))
        rclpy.spin_once(node, timeout_sec=0.45)
        k += 1
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
