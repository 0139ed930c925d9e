"""A talker or a listener node for the cross-process DDS test (run as a script).

    python ros_peer.py talk     publishes a Detection2DArray and an ObjectChangeArray at 5 Hz
    python ros_peer.py listen   prints what it received (and the publishers' type hashes) as JSON
"""
from __future__ import annotations

import json
import sys
import time

import rclpy
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from objcd_msgs.msg import ObjectChange, ObjectChangeArray
from vision_msgs.msg import Detection2D, Detection2DArray, ObjectHypothesisWithPose

QOS = QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE,
                 durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)


def _detection(cls: str, score: float, cx: float, cy: float) -> Detection2D:
    d = Detection2D()
    d.header.frame_id = "camera_optical_frame"
    d.header.stamp.sec, d.header.stamp.nanosec = 1700000000, 500
    h = ObjectHypothesisWithPose()
    h.hypothesis.class_id, h.hypothesis.score = cls, score
    d.results.append(h)
    d.bbox.center.position.x, d.bbox.center.position.y = cx, cy
    d.bbox.size_x, d.bbox.size_y = 40.0, 80.0
    d.id = f"{cls}-1"
    return d


def talk() -> None:
    node = rclpy.create_node("objcd_test_talker")
    pub_d = node.create_publisher(Detection2DArray, "detections", QOS)
    pub_c = node.create_publisher(ObjectChangeArray, "changes", QOS)
    det = Detection2DArray()
    det.header = _detection("x", 0, 0, 0).header
    det.detections = [_detection("traffic_sign", 0.9, 100.5, 200.25), _detection("bench", 0.6, 5, 6)]
    ch = ObjectChangeArray()
    ch.header = det.header
    ch.keyframe_header.frame_id = "map_camera_optical_frame"
    ch.keyframe_header.stamp.sec = 1690000000
    ch.map_keyframe_id = "kf-42"
    ch.fundamental_source = ObjectChangeArray.SOURCE_ESTIMATED
    ch.fundamental_matrix = [float(i) for i in range(9)]
    ch.inlier_count = 321
    c = ObjectChange()
    c.status = ObjectChange.APPEARED
    c.live = det.detections[0]
    c.live_index, c.keyframe_index = 0, -1
    c.match_confidence, c.change_distance = 0.0, ObjectChange.NO_DISTANCE
    ch.changes = [c]
    end = time.monotonic() + 60
    while rclpy.ok() and time.monotonic() < end:
        pub_d.publish(det)
        pub_c.publish(ch)
        rclpy.spin_once(node, timeout_sec=0.2)


def listen() -> None:
    node = rclpy.create_node("objcd_test_listener")
    got: dict = {}

    def on_det(msg: Detection2DArray) -> None:
        got["detections"] = [
            {"class": d.results[0].hypothesis.class_id, "score": d.results[0].hypothesis.score,
             "cx": d.bbox.center.position.x, "cy": d.bbox.center.position.y, "id": d.id}
            for d in msg.detections]
        got["frame_id"] = msg.header.frame_id

    def on_change(msg: ObjectChangeArray) -> None:
        got["changes"] = {"keyframe_id": msg.map_keyframe_id, "keyframe_sec": msg.keyframe_header.stamp.sec,
                          "keyframe_frame": msg.keyframe_header.frame_id, "source": msg.fundamental_source,
                          "distance": msg.changes[0].change_distance,
                          "F": list(msg.fundamental_matrix), "inliers": msg.inlier_count,
                          "status": [c.status for c in msg.changes],
                          "live_class": msg.changes[0].live.results[0].hypothesis.class_id,
                          "keyframe_index": msg.changes[0].keyframe_index}

    node.create_subscription(Detection2DArray, "detections", on_det, QOS)
    node.create_subscription(ObjectChangeArray, "changes", on_change, QOS)
    end = time.monotonic() + 45
    while time.monotonic() < end and not ("detections" in got and "changes" in got):
        rclpy.spin_once(node, timeout_sec=0.1)
    hashes = {}
    for topic in ("detections", "changes"):
        infos = node.get_publishers_info_by_topic(topic)
        hashes[topic] = [str(i.topic_type_hash) for i in infos]
    got["type_hashes"] = hashes
    got["rmw"] = rclpy.get_rmw_implementation_identifier()
    print(json.dumps(got))


if __name__ == "__main__":
    rclpy.init()
    try:
        {"talk": talk, "listen": listen}[sys.argv[1]]()
    finally:
        rclpy.try_shutdown()
