"""Image decoding with its size checked first (the CLI, the dataset loader, the node, replay, map bags).

Every encoded image is sized from its own header before OpenCV sees a byte of it, and
refused above a pixel cap, so a few kB claiming 100000 x 100000 pixels cost nothing.
``encoded_size(data)`` knows the formats OpenCV decodes whose size can be read safely:
JPEG (every marker segment is walked to the first SOF, wherever it is), PNG (IHDR), BMP
(both header kinds), WebP (VP8 / VP8L / VP8X), TIFF (the first IFD, classic and BigTIFF),
PBM/PGM/PPM/PAM/PFM, Sun raster and Radiance HDR. GIF, AVIF, JPEG 2000, OpenEXR and
anything else are refused (``UNSIZED``): their decoders allocate from fields this module
does not check. ``decode_image(data, max_pixels)`` is the one decoding function.
"""
from __future__ import annotations

import re
import struct
from pathlib import Path
from typing import Optional, Union

import cv2
import numpy as np

MAX_IMAGE_PIXELS = 1 << 27
"""Largest image read_image decodes: 134 M pixels (about 400 MB as 8-bit BGR).

OpenCV's own limit (CV_IO_MAX_IMAGE_PIXELS, 2^30) lets a few-kB file allocate
gigabytes; ours stays far above any camera frame (a 4K frame is 8.3 M pixels).
Frames from ROS messages have their own, lower cap (the ``max_image_pixels`` parameter)."""

UNSIZED = ("GIF", "AVIF", "JPEG 2000", "OpenEXR")
"""Formats OpenCV decodes that are refused: their size is not checked here."""


class ImageRefused(ValueError):
    """An encoded image not decoded: ``too_large`` when it claims more than the cap, else unusable."""

    def __init__(self, message: str, too_large: bool = False) -> None:
        super().__init__(message)
        self.too_large = too_large


Data = Union[bytes, bytearray, memoryview]


def _u(data: Data, fmt: str, at: int) -> tuple:
    if at < 0 or at + struct.calcsize(fmt) > len(data):
        raise ImageRefused("its header is cut off")
    return struct.unpack_from(fmt, data, at)


def _png_size(d: Data) -> tuple[int, int]:
    if bytes(d[12:16]) != b"IHDR":
        raise ImageRefused("PNG without an IHDR chunk first")
    return _u(d, ">II", 16)


def _bmp_size(d: Data) -> tuple[int, int]:
    (hsize,) = _u(d, "<I", 14)
    if hsize == 12:  # OS/2 BITMAPCOREHEADER: 16-bit sizes
        return _u(d, "<HH", 18)
    w, h = _u(d, "<ii", 18)
    return abs(w), abs(h)


def _jpeg_size(d: Data) -> tuple[int, int]:
    """The first SOFn of a JPEG, walking every marker segment (an SOF may sit after megabytes of APPn);
    strict: bytes between segments, an SOS before the SOF or a frame of other than 1, 3 or 4
    components are refused (libjpeg would skip or fail where this walk could disagree with it)."""
    i, n = 2, len(d)
    while True:
        if i + 4 > n:
            raise ImageRefused("JPEG without a frame header (SOF) before its end")
        if d[i] != 0xFF:
            raise ImageRefused(f"JPEG with stray bytes at offset {i} where a marker should be")
        marker = d[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            raise ImageRefused("JPEG whose scan or end comes before its frame header (SOF)")
        (length,) = _u(d, ">H", i + 2)
        if length < 2:
            raise ImageRefused(f"JPEG segment at offset {i} with length {length}")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            _p, h, w, nc = _u(d, ">BHHB", i + 4)
            if nc not in (1, 3, 4):
                raise ImageRefused(f"JPEG frame with {nc} components")
            return w, h
        i += 2 + length


def _webp_size(d: Data) -> tuple[int, int]:
    kind = bytes(d[12:16])
    if kind == b"VP8X":
        b = bytes(d[24:30])
        if len(b) < 6:
            raise ImageRefused("its header is cut off")
        return 1 + int.from_bytes(b[:3], "little"), 1 + int.from_bytes(b[3:], "little")
    if kind == b"VP8L":
        if len(d) < 25 or d[20] != 0x2F:
            raise ImageRefused("WebP lossless header is damaged")
        (bits,) = _u(d, "<I", 21)
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    if kind == b"VP8 ":
        if bytes(d[23:26]) != b"\x9d\x01\x2a":
            raise ImageRefused("WebP lossy header is damaged")
        w, h = _u(d, "<HH", 26)
        return w & 0x3FFF, h & 0x3FFF
    raise ImageRefused(f"WebP with a first chunk {kind!r}")


_TIFF_TYPES = {3: ("H", 2), 4: ("I", 4), 16: ("Q", 8)}  # SHORT, LONG, LONG8


def _tiff_size(d: Data) -> tuple[int, int]:
    e = "<" if bytes(d[:2]) == b"II" else ">"
    (magic,) = _u(d, e + "H", 2)
    big = magic == 43
    if big:
        (off,) = _u(d, e + "Q", 8)
        (count,) = _u(d, e + "Q", off)
        at, entry = off + 8, 20
    else:
        (off,) = _u(d, e + "I", 4)
        (count,) = _u(d, e + "H", off)
        at, entry = off + 2, 12
    if count > 4096:
        raise ImageRefused(f"TIFF directory with {count} entries")
    size: dict = {}
    for k in range(count):
        tag, typ = _u(d, e + "HH", at + k * entry)
        if tag in (256, 257) and typ in _TIFF_TYPES:
            code, _n = _TIFF_TYPES[typ]
            size[tag] = _u(d, e + code, at + k * entry + (12 if big else 8))[0]
    if 256 not in size or 257 not in size:
        raise ImageRefused("TIFF without ImageWidth / ImageLength in its first directory")
    return size[256], size[257]


def _netpbm_size(d: Data) -> tuple[int, int]:
    head = bytes(d[:4096])
    if head[:2] == b"P7":  # PAM: WIDTH / HEIGHT lines up to ENDHDR
        w = re.search(rb"\nWIDTH\s+(\d{1,10})\s", head)
        h = re.search(rb"\nHEIGHT\s+(\d{1,10})\s", head)
        if not (w and h):
            raise ImageRefused("PAM header without WIDTH / HEIGHT")
        return int(w.group(1)), int(h.group(1))
    text = re.sub(rb"#[^\n]*", b" ", head[2:])  # PBM/PGM/PPM and PFM: width height after the magic
    m = re.match(rb"\s*(\d{1,10})\s+(\d{1,10})\s", text)
    if not m:
        raise ImageRefused("netpbm header without a width and height")
    return int(m.group(1)), int(m.group(2))


def _hdr_size(d: Data) -> tuple[int, int]:
    head = bytes(d[:65536])
    m = re.search(rb"\n\n([-+][YX]) (\d{1,10}) ([-+][YX]) (\d{1,10})\n", head)
    if not m:
        raise ImageRefused("Radiance HDR header without a resolution line")
    a, b = int(m.group(2)), int(m.group(4))
    return (b, a) if m.group(1)[1:] == b"Y" else (a, b)


def _sun_size(d: Data) -> tuple[int, int]:
    return _u(d, ">II", 4)


def _format(d: Data) -> str:
    """The format the leading bytes say (what OpenCV goes by), '' when none of those OpenCV knows."""
    b = bytes(d[:16])
    if b[:8] == b"\x89PNG\r\n\x1a\n":
        return "PNG"
    if b[:2] == b"\xff\xd8":
        return "JPEG"
    if b[:2] == b"BM":
        return "BMP"
    if b[:4] == b"RIFF" and b[8:12] == b"WEBP":
        return "WebP"
    if b[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "TIFF"
    if re.match(rb"P[1-7]\s", b) or b[:3] in (b"PF\n", b"Pf\n"):
        return "netpbm"
    if b[:2] == b"#?":
        return "Radiance HDR"
    if b[:4] == b"\x59\xa6\x6a\x95":
        return "Sun raster"
    if b[:6] in (b"GIF87a", b"GIF89a"):
        return "GIF"
    if b[4:8] == b"ftyp":
        return "AVIF"
    if b[:4] == b"\xff\x4f\xff\x51" or b[4:8] == b"jP  ":
        return "JPEG 2000"
    if b[:4] == b"\x76\x2f\x31\x01":
        return "OpenEXR"
    return ""


_SIZERS = {"PNG": _png_size, "JPEG": _jpeg_size, "BMP": _bmp_size, "WebP": _webp_size, "TIFF": _tiff_size,
           "netpbm": _netpbm_size, "Radiance HDR": _hdr_size, "Sun raster": _sun_size}


def encoded_size(data: Data) -> tuple[str, int, int]:
    """(format, width, height) of an encoded image from its header; ImageRefused when the format is
    not one whose size is checked here or its header is damaged."""
    fmt = _format(data)
    if fmt in UNSIZED:
        raise ImageRefused(f"{fmt} is not decoded here (its size cannot be checked before decoding; "
                           "use PNG or JPEG)")
    if not fmt:
        raise ImageRefused("not an image format this reader decodes (PNG, JPEG, BMP, WebP, TIFF, PNM, "
                           "Sun raster, Radiance HDR)")
    try:
        w, h = _SIZERS[fmt](data)
    except ImageRefused as exc:
        raise ImageRefused(f"{fmt}: {exc}") from None
    return fmt, int(w), int(h)


def header_size(data: Data) -> Optional[tuple[int, int]]:
    """(width, height) an image header claims; None when it cannot be sized (see ``encoded_size``)."""
    try:
        return encoded_size(data)[1:]
    except ImageRefused:
        return None


_LOG_LEVEL_ERROR = 2  # cv::utils::logging::LOG_LEVEL_ERROR


def _opencv_log_level():
    """(get, set) of OpenCV's log level: cv2.utils.logging in 4.12+, cv2.* before; None if neither."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    for mod in (logging, cv2):
        if mod is not None and hasattr(mod, "getLogLevel") and hasattr(mod, "setLogLevel"):
            return mod.getLogLevel, mod.setLogLevel
    return None


def check_encoded(data: Data, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[str, int, int]:
    """``encoded_size`` under a cap: ImageRefused (``too_large``) above ``max_pixels`` or for a zero size."""
    fmt, w, h = encoded_size(data)
    if w <= 0 or h <= 0:
        raise ImageRefused(f"its {fmt} header claims {w}x{h} pixels")
    if w * h > max_pixels:
        raise ImageRefused(f"its {fmt} header claims {w}x{h} pixels, more than the {max_pixels} allowed",
                           too_large=True)
    return fmt, w, h


def decode_image(data: Data, max_pixels: int = MAX_IMAGE_PIXELS, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """Decode an encoded image whose header size was checked first (``check_encoded``); ImageRefused
    says why not (one line, no OpenCV log lines)."""
    if len(data) == 0:
        raise ImageRefused("no data")
    fmt, w, h = check_encoded(data, max_pixels)
    quiet = _opencv_log_level()
    level = quiet[0]() if quiet else None
    if quiet:
        quiet[1](_LOG_LEVEL_ERROR)  # no "[ WARN] ..." lines from the decoder: our message says it
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        detail = str(exc).strip().splitlines()[-1] if str(exc).strip() else "OpenCV error"
        raise ImageRefused(f"{fmt} does not decode: {detail}") from None
    finally:
        if quiet:
            quiet[1](level)
    if img is None:
        raise ImageRefused(f"{fmt} does not decode (damaged or truncated)")
    if img.shape[0] * img.shape[1] > max_pixels:  # a decoder that disagreed with the header
        raise ImageRefused(f"decoded to {img.shape[1]}x{img.shape[0]} pixels, more than the {max_pixels} "
                           "allowed", too_large=True)
    return img


def read_image(path: Union[str, Path], flags: int = cv2.IMREAD_COLOR,
               max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Decode an image file; every failure is one ValueError / FileNotFoundError naming the file.

    FileNotFoundError: the file does not exist. ValueError: it is a folder, cannot be
    opened, claims more than ``max_pixels`` pixels, or is not an image this reader
    decodes (damaged, truncated, another format; see ``encoded_size``).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such image file: {str(p)!r}")
    if p.is_dir():
        raise ValueError(f"{str(p)!r} is a folder, not an image file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot open image {str(p)!r}: {exc.strerror or exc}") from None
    if not data:
        raise ValueError(f"cannot decode image {str(p)!r}: the file is empty")
    try:
        return decode_image(data, max_pixels, flags)
    except ImageRefused as exc:
        verb = "image" if exc.too_large else "cannot decode image"
        raise ValueError(f"{verb} {str(p)!r}: {exc}") from None
