"""Message conversion both ways: rclpy and rosbags message objects in, rclpy messages out.

No node and no rclpy.init: message classes only (the DDS tests are in test_change_node.py).
"""
from __future__ import annotations

import array
import math

import cv2
import numpy as np
import pytest

from objcd_ros.pipeline import InputError, SkipReason
from objcd_ros.pipeline import messages as pm
from objcd_ros.ros import convert as cv

RNG = np.random.default_rng(5)
BGR = RNG.integers(0, 256, (6, 7, 3), dtype=np.uint8)


def _rclpy_image(enc: str, pad: int = 0, bgr: np.ndarray = BGR):
    from sensor_msgs.msg import Image

    conv = {"bgr8": bgr, "rgb8": bgr[:, :, ::-1], "mono8": cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)[:, :, None],
            "bgra8": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA), "rgba8": cv2.cvtColor(bgr, cv2.COLOR_BGR2RGBA)}[enc]
    h, w, c = conv.shape
    rows = np.zeros((h, w * c + pad), np.uint8)
    rows[:, :w * c] = conv.reshape(h, -1)
    m = Image(height=h, width=w, encoding=enc, step=w * c + pad)
    m.data = rows.tobytes()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 12, 345, "cam"
    return m


@pytest.mark.parametrize("enc", ["bgr8", "rgb8", "mono8", "bgra8", "rgba8"])
@pytest.mark.parametrize("pad", [0, 3])
def test_image_encodings(enc, pad):
    m = _rclpy_image(enc, pad)
    out = pm.image_to_bgr(m)
    expect = BGR if enc != "mono8" else np.repeat(cv2.cvtColor(BGR, cv2.COLOR_BGR2GRAY)[:, :, None], 3, 2)
    assert out.shape == (6, 7, 3) and out.dtype == np.uint8
    assert np.array_equal(out, expect)
    if enc != "mono8":  # a view of the message's own buffer, no copy
        assert np.shares_memory(out, np.frombuffer(m.data, np.uint8))


def test_rosbags_messages_convert_like_rclpy_ones():
    from objcd_ros.data.synth_bag import _Msgs

    msgs = _Msgs()
    K = np.array([[100.0, 0, 3.5], [0, 100.0, 3.0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    T[:3, 3] = [1.0, 2.0, 3.0]
    ns = 1_700_000_000_123_456_789
    img = msgs.ts.deserialize_cdr(msgs.image(ns, "cam", BGR), msgs.Image.__msgtype__)
    info = msgs.ts.deserialize_cdr(msgs.info(ns, "cam", K, 7, 6), msgs.Info.__msgtype__)
    pose = msgs.ts.deserialize_cdr(msgs.pose(ns, T), msgs.PoseStamped.__msgtype__)
    assert isinstance(img.data, np.ndarray)  # rosbags gives numpy where rclpy gives array.array
    f = pm.frame_from_msgs(img, info, pose)
    assert f.stamp_ns == ns and f.frame_id == "cam"
    assert np.array_equal(f.image, BGR) and np.allclose(f.K, K) and np.allclose(f.pose, T, atol=1e-9)


def test_compressed_images():
    from sensor_msgs.msg import CompressedImage

    big = cv2.resize(BGR, (64, 48), interpolation=cv2.INTER_NEAREST)
    for fmt, ext in (("png", ".png"), ("rgb8; jpeg compressed bgr8", ".jpg")):
        m = CompressedImage(format=fmt)
        m.data = cv2.imencode(ext, big)[1].tobytes()
        out = pm.any_image_to_bgr(m)
        assert out.shape == (48, 64, 3)
        assert np.abs(out.astype(int) - big).mean() < (0.5 if ext == ".png" else 20)
    with pytest.raises(InputError, match="unsupported compressed format") as e:
        pm.compressed_to_bgr(CompressedImage(format="tiff", data=b"1234"))
    assert e.value.reason == SkipReason.BAD_IMAGE
    with pytest.raises(InputError, match="cannot be decoded"):
        pm.compressed_to_bgr(CompressedImage(format="jpeg", data=b"not a jpeg at all"))


def huge_png(w: int = 100000, h: int = 100000) -> bytes:
    """A small valid PNG whose IHDR (with a correct CRC) claims w x h pixels."""
    import struct
    import zlib

    data = bytearray(cv2.imencode(".png", BGR)[1].tobytes())
    ihdr = b"IHDR" + struct.pack(">II", w, h) + bytes(data[24:29])
    data[12:29] = ihdr
    data[29:33] = struct.pack(">I", zlib.crc32(ihdr) & 0xFFFFFFFF)
    return bytes(data)


def test_compressed_image_claiming_a_huge_size_is_a_bad_image():
    """OpenCV raises cv2.error on such a header; it must be an InputError (a counted
    bad-image skip), not an exception that ends a replay."""
    from sensor_msgs.msg import CompressedImage

    with pytest.raises(InputError, match="too large") as e:
        pm.compressed_to_bgr(CompressedImage(format="png", data=huge_png()))
    assert e.value.reason == SkipReason.BAD_IMAGE


def _bad(fn, reason, match, *args):
    with pytest.raises(InputError, match=match) as e:
        fn(*args)
    assert e.value.reason == reason


def test_bad_images_are_refused_with_a_reason():
    from sensor_msgs.msg import Image

    m = _rclpy_image("bgr8")
    m.step = 20
    _bad(pm.image_to_bgr, SkipReason.BAD_IMAGE, "step 20 < width 7", m)
    m = _rclpy_image("bgr8")
    m.data = array.array("B", bytes(50))
    _bad(pm.image_to_bgr, SkipReason.BAD_IMAGE, "truncated", m)
    _bad(pm.image_to_bgr, SkipReason.BAD_IMAGE, "zero size", Image(height=0, width=5, encoding="bgr8", step=15))
    _bad(pm.image_to_bgr, SkipReason.BAD_IMAGE, "too large",
         Image(height=100000, width=100000, encoding="bgr8", step=300000))
    m = _rclpy_image("bgr8")
    m.encoding = "32FC1"
    _bad(pm.image_to_bgr, SkipReason.BAD_IMAGE, "unsupported image encoding '32FC1'", m)


def test_camera_info_and_pose_validation():
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo

    info = CameraInfo(height=6, width=7)
    info.k = [100.0, 0.0, 3.5, 0.0, 90.0, 3.0, 0.0, 0.0, 1.0]
    assert np.allclose(pm.camera_info_to_K(info, (6, 7)), np.reshape(info.k, (3, 3)))
    _bad(pm.camera_info_to_K, SkipReason.CAMERA_INFO_MISMATCH, "camera_info is 7x6 but the image is 8x6",
         info, (6, 8))
    nan = CameraInfo(height=6, width=7)
    nan.k = [math.nan, 0.0, 3.5, 0.0, 90.0, 3.0, 0.0, 0.0, 1.0]
    _bad(pm.camera_info_to_K, SkipReason.BAD_CAMERA_INFO, "NaN", nan)
    _bad(pm.camera_info_to_K, SkipReason.BAD_CAMERA_INFO, "not a pinhole", CameraInfo(height=6, width=7))
    p = PoseStamped()
    p.pose.orientation.w = 1.0
    p.pose.position.x = 2.0
    assert np.allclose(pm.pose_to_matrix(p)[:3, 3], [2, 0, 0])
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()
    p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w = (2 * q).tolist()
    assert np.allclose(pm.pose_to_matrix(p)[:3, :3], Rotation.from_quat(q).as_matrix())  # normalised
    p.pose.position.y = math.nan
    _bad(pm.pose_to_matrix, SkipReason.BAD_POSE, "NaN", p)
    zero = PoseStamped()
    zero.pose.orientation.w = 0.0
    _bad(pm.pose_to_matrix, SkipReason.BAD_POSE, "zero quaternion", zero)


def test_external_detections_in():
    from vision_msgs.msg import Detection2D, Detection2DArray, ObjectHypothesisWithPose

    d = Detection2D()
    d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y = 50.0, 40.0, 20.0, 10.0
    for cls, score in (("car", 0.3), ("bus", 0.8)):
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id, h.hypothesis.score = cls, score
        d.results.append(h)
    msg = Detection2DArray(detections=[d])
    ext = pm.detections_from_msg(msg)
    assert ext.class_names == ["bus"] and np.allclose(ext.boxes, [[40, 35, 60, 45]]) and np.isclose(ext.scores[0], 0.8)
    d.bbox.size_x = -1.0
    _bad(pm.detections_from_msg, SkipReason.BAD_DETECTIONS, "finite, positive", msg)


def test_result_messages_out():
    """A real PipelineResult -> every output message, serialized and read back: live
    header everywhere, image sizes, indices into the detection arrays, no NaN."""
    import torch
    from rclpy.serialization import deserialize_message, serialize_message

    from objcd_msgs.msg import ObjectChange, ObjectChangeArray
    from objcd_ros.model import ModelConfig, OBJCDNet
    from objcd_ros.pipeline import ChangePipeline, ExternalDetections, Frame, PipelineConfig
    from sensor_msgs.msg import Image
    from vision_msgs.msg import Detection2DArray

    torch.manual_seed(0)
    cfg = ModelConfig.from_file("config/model_default.yaml")
    cfg.method = "nn"
    p = ChangePipeline(OBJCDNet(cfg, load_pretrained=False), PipelineConfig(detection_source="external"))
    p.set_thresholds(gamma=0.0)
    img_k = RNG.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    img_l = RNG.integers(0, 256, (100, 160, 3), dtype=np.uint8)
    boxes = np.array([[10, 10, 40, 50], [60, 20, 100, 80]], np.float32)
    p.add_keyframe(Frame(5_000_000_001, "map_cam", img_k, None, None,
                         ExternalDetections(boxes, ["a", "b"], [0.9, 0.8])), "kf-7")
    res = p.process(Frame(9_000_000_002, "cam", img_l, None, None,
                          ExternalDetections(boxes[:1] + 30, ["a"], [0.7])))
    assert res.ok
    msgs = cv.result_msgs(res, img_l, img_k)
    assert set(msgs) == {"detections", "keyframe_detections", "changes", "change_mask", "keyframe_change_mask",
                         "debug_image"}
    types = {"detections": Detection2DArray, "keyframe_detections": Detection2DArray,
             "changes": ObjectChangeArray, "change_mask": Image, "keyframe_change_mask": Image, "debug_image": Image}
    back = {k: deserialize_message(serialize_message(m), types[k]) for k, m in msgs.items()}
    for m in back.values():
        assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (9, 2, "cam")
    assert (back["change_mask"].height, back["change_mask"].width, back["change_mask"].encoding) == (100, 160, "mono8")
    assert (back["keyframe_change_mask"].height, back["keyframe_change_mask"].width) == (90, 120)
    dbg = back["debug_image"]
    assert dbg.encoding == "rgb8" and dbg.width == 280 and dbg.step == 3 * 280 and len(dbg.data) == dbg.height * dbg.step
    ch = back["changes"]
    assert ch.map_keyframe_id == "kf-7" and ch.keyframe_header.frame_id == "map_cam"
    assert (ch.keyframe_header.stamp.sec, ch.keyframe_header.stamp.nanosec) == (5, 1)
    assert ch.fundamental_source == ObjectChangeArray.SOURCE_NONE and list(ch.fundamental_matrix) == [0.0] * 9
    kd = back["keyframe_detections"]
    assert [d.id for d in kd.detections] == ["kf-7/0", "kf-7/1"]
    assert kd.detections[0].header.frame_id == "map_cam"  # boxes are keyframe pixels
    assert len(back["detections"].detections) == 1
    for c in ch.changes:
        assert c.status != ObjectChange.UNKNOWN
        assert all(math.isfinite(v) for v in (c.match_confidence, c.change_distance))
        if c.live_index >= 0:
            d = back["detections"].detections[c.live_index]
            assert d.bbox.center.position.x == c.live.bbox.center.position.x
        if c.keyframe_index >= 0:
            assert c.map_object_id == kd.detections[c.keyframe_index].id
        else:
            assert c.map_object_id == ""
        if c.live_index < 0 or c.keyframe_index < 0:
            assert c.change_distance == ObjectChange.NO_DISTANCE and c.match_confidence == 0.0
    assert len(ch.changes) >= 2
    li = cv.label_info_msg(["a", "b"], cv.header_msg(0, "cam"), 0.5)
    assert [(v.class_id, v.class_name) for v in li.class_map] == [(0, "a"), (1, "b")]
