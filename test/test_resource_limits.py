"""Issue 17 items 1, 2, 5: hostile images and boxes are refused or cut before anything is allocated by
the size they claim (imageio, the message converters, the pipeline)."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from attacks import jpeg_late_sof, png_claiming, small_jpeg
from objcd_ros import imageio
from objcd_ros.imageio import ImageRefused, check_encoded, decode_image, encoded_size
from objcd_ros.pipeline import ChangePipeline, ExternalDetections, Frame, PipelineConfig, SkipReason
from objcd_ros.pipeline.core import clip_to_image
from objcd_ros.pipeline.skip import InputError
from objcd_ros.pipeline import messages as cv
from test_pipeline import model  # noqa: F401 - the untrained 3-class model fixture

IMG = (np.arange(37 * 53 * 3) % 251).astype(np.uint8).reshape(37, 53, 3)


# ---------------------------------------------------------------- item 2: every format sized before decoding
@pytest.mark.parametrize("ext,fmt", [(".png", "PNG"), (".jpg", "JPEG"), (".bmp", "BMP"), (".webp", "WebP"),
                                     (".tiff", "TIFF"), (".ppm", "netpbm"), (".pgm", "netpbm"),
                                     (".pbm", "netpbm"), (".pam", "netpbm"), (".pfm", "netpbm"),
                                     (".hdr", "Radiance HDR"), (".ras", "Sun raster")])
def test_every_sized_format_reports_the_size_opencv_decodes(ext, fmt):
    img = IMG.astype(np.float32) / 255 if ext in (".hdr", ".pfm") else IMG
    if ext in (".pgm", ".pbm"):
        img = cv2.cvtColor(IMG, cv2.COLOR_BGR2GRAY)
    params = [cv2.IMWRITE_WEBP_QUALITY, 101] if ext == ".webp" else []
    ok, buf = cv2.imencode(ext, img, params)
    assert ok
    data = buf.tobytes()
    assert encoded_size(data) == (fmt, 53, 37)
    decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    assert decoded.shape[:2] == (37, 53)
    with pytest.raises(ImageRefused, match="53x37 pixels, more than the 1000") as e:
        decode_image(data, max_pixels=1000)
    assert e.value.too_large
    assert decode_image(data, max_pixels=53 * 37).shape[:2] == (37, 53)


def test_webp_lossy_and_tiff_bigendian_headers():
    ok, buf = cv2.imencode(".webp", IMG, [cv2.IMWRITE_WEBP_QUALITY, 80])
    assert encoded_size(buf.tobytes()) == ("WebP", 53, 37)
    # a big-endian TIFF claiming 100000 x 100000 in its first IFD
    ifd = struct.pack(">H", 2) + struct.pack(">HHII", 256, 4, 1, 100000) + struct.pack(">HHII", 257, 4, 1, 100000)
    tiff = b"MM\x00*" + struct.pack(">I", 8) + ifd + b"\x00" * 8
    with pytest.raises(ImageRefused, match="100000x100000") as e:
        check_encoded(tiff, 1 << 27)
    assert e.value.too_large


@pytest.mark.parametrize("head,name", [(b"GIF89a" + bytes(20), "GIF"), (b"\x00\x00\x00\x1cftypavif" + bytes(20), "AVIF"),
                                       (b"\xff\x4f\xff\x51" + bytes(40), "JPEG 2000"),
                                       (b"\x00\x00\x00\x0cjP  \r\n\x87\n" + bytes(20), "JPEG 2000"),
                                       (b"\x76\x2f\x31\x01" + bytes(40), "OpenEXR")])
def test_formats_that_cannot_be_sized_are_refused(head, name):
    with pytest.raises(ImageRefused, match=f"{name} is not decoded here") as e:
        decode_image(head)
    assert not e.value.too_large


def test_jpeg_with_its_sof_after_a_64_kib_app1_segment_is_refused_before_decoding():
    data = jpeg_late_sof(20000, 20000)
    assert len(data) > 65536 and data.index(b"\xff\xc0") > 65536  # the old check read only the first 64 KiB
    assert encoded_size(data) == ("JPEG", 20000, 20000)
    from sensor_msgs.msg import CompressedImage

    with pytest.raises(InputError, match="claims 20000x20000 pixels") as e:
        cv.compressed_to_bgr(CompressedImage(format="jpeg", data=data))
    assert e.value.reason == SkipReason.IMAGE_TOO_LARGE
    # the same segment in front of a real frame header still decodes
    ok = jpeg_late_sof(32, 24)
    assert cv.compressed_to_bgr(CompressedImage(format="jpeg", data=ok)).shape == (24, 32, 3)


def test_jpeg_walk_is_strict_where_libjpeg_could_disagree():
    data = small_jpeg()
    with pytest.raises(ImageRefused, match="stray bytes"):
        encoded_size(data[:2] + b"junk" + data[2:])
    sos = data.index(b"\xff\xda")
    sof = data.index(b"\xff\xc0")
    seg = data[sof:sof + 2 + struct.unpack(">H", data[sof + 2:sof + 4])[0]]
    no_sof = data.replace(seg, b"")
    assert sos > sof
    with pytest.raises(ImageRefused, match="before its frame header"):
        encoded_size(no_sof)
    with pytest.raises(ImageRefused, match="without a frame header"):
        encoded_size(data[:sof])


def test_read_image_names_the_file_and_the_claim(tmp_path):
    p = tmp_path / "late.jpg"
    p.write_bytes(jpeg_late_sof(30000, 30000))
    with pytest.raises(ValueError, match=r"late\.jpg.*30000x30000"):
        imageio.read_image(p)
    assert imageio.header_size(png_claiming(7, 9)) == (7, 9)


# ---------------------------------------------------------------- item 5: max_image_pixels
def test_raw_images_are_capped_by_declared_size_and_data_length():
    from sensor_msgs.msg import Image

    big = Image(height=8000, width=8000, encoding="bgr8", step=24000, data=bytes(100))
    with pytest.raises(InputError, match="8000x8000") as e:
        cv.image_to_bgr(big)
    assert e.value.reason == SkipReason.IMAGE_TOO_LARGE
    small = Image(height=40, width=40, encoding="bgr8", step=120, data=bytes(4800))
    with pytest.raises(InputError, match="1000 pixels") as e:
        cv.image_to_bgr(small, max_pixels=1000)
    assert e.value.reason == SkipReason.IMAGE_TOO_LARGE
    short = Image(height=40, width=40, encoding="bgr8", step=120, data=bytes(100))
    with pytest.raises(InputError, match="truncated") as e:
        cv.image_to_bgr(short)
    assert e.value.reason == SkipReason.BAD_IMAGE
    assert cv.image_to_bgr(small).shape == (40, 40, 3)


def test_max_image_pixels_is_a_documented_parameter():
    from objcd_ros.pipeline import params as P

    p = P.PARAMS["max_image_pixels"]
    assert p.default == 3840 * 2160 and "refused" in p.description
    assert P.validate("max_image_pixels", 0) is not None
    assert P.pipeline_config(P.defaults()).max_image_pixels == 3840 * 2160
    assert P.PARAMS["max_chunk_bytes"].default == 64 << 20


# ---------------------------------------------------------------- item 1 and 5 in the pipeline
def test_clip_to_image_cuts_and_drops():
    d = ExternalDetections(np.array([[-10000, -10000, 10000, 10000], [5, 5, 20, 20], [500, 500, 600, 600],
                                     [10, 10, 30, 1e9]], np.float32), ["a", "b", "c", "d"], [0.9, 0.8, 0.7, 0.6])
    out, n = clip_to_image(d, (48, 64))
    assert n == 3 and out.class_names == ["a", "b", "d"]
    np.testing.assert_array_equal(out.boxes, [[0, 0, 64, 48], [5, 5, 20, 20], [10, 10, 30, 48]])


def test_a_20000_pixel_box_is_clipped_before_mask_pasting_and_counted(model):
    img = (np.arange(96 * 128 * 3) % 251).astype(np.uint8).reshape(96, 128, 3)
    K = np.array([[100, 0, 64], [0, 100, 48], [0, 0, 1]], float)
    boxes = np.array([[10, 10, 50, 60], [-9990, -9990, 10010, 10010]], np.float32)
    dets = ExternalDetections(boxes, ["bin", "sign"], [0.9, 0.8])
    p = ChangePipeline(model, PipelineConfig(detection_source="external"))
    p.set_thresholds(gamma=0.0)
    assert p.add_keyframe(Frame(1, "map", img, K, np.eye(4), dets)).ok
    out = p.process(Frame(2, "cam", img, K, np.eye(4), dets))
    assert out.ok and p.clipped_detections == 2  # the keyframe's box and the live one
    assert out.change.live.boxes.max() <= 128 and out.change.live_mask.shape == (96, 128)
    p.close()


def test_frames_above_max_image_pixels_are_refused_with_a_reason(model):
    p = ChangePipeline(model, PipelineConfig(max_image_pixels=64 * 48))
    small = np.zeros((48, 64, 3), np.uint8)
    big = np.zeros((49, 64, 3), np.uint8)
    kf = p.add_keyframe(Frame(1, "map", big))
    assert not kf.ok and kf.reason == SkipReason.IMAGE_TOO_LARGE and "64x49" in kf.detail
    assert p.add_keyframe(Frame(1, "map", small)).ok
    s = p.process(Frame(2, "cam", big))
    assert s.reason == SkipReason.IMAGE_TOO_LARGE and "max_image_pixels 3072" in s.detail
    p.close()
    p = ChangePipeline(model, PipelineConfig())  # the default: 4K UHD
    assert p.add_keyframe(Frame(1, "map", small)).ok
    huge = np.zeros((8000, 8000, 3), np.uint8)  # calloc: pages never touched
    s = p.process(Frame(2, "cam", huge))
    assert s.reason == SkipReason.IMAGE_TOO_LARGE and "8000x8000" in s.detail
    p.close()
