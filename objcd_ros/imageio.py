"""Reading image files with one clear error (used by the CLI and the dataset loader).

The size a PNG, JPEG or BMP header claims is checked before anything is decoded,
so a small file claiming 100000 x 100000 pixels is refused in one line instead of
making OpenCV allocate (or assert on) a huge buffer.
"""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Optional, Union

import cv2
import numpy as np

MAX_IMAGE_PIXELS = 1 << 27
"""Largest image read_image decodes: 134 M pixels (about 400 MB as 8-bit BGR).

OpenCV's own limit (CV_IO_MAX_IMAGE_PIXELS, 2^30) lets a few-kB file allocate
gigabytes; ours stays far above any camera frame (a 4K frame is 8.3 M pixels)."""


def _png_size(head: bytes) -> Optional[tuple[int, int]]:
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24 and head[12:16] == b"IHDR":
        return struct.unpack(">II", head[16:24])
    return None


def _bmp_size(head: bytes) -> Optional[tuple[int, int]]:
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return abs(w), abs(h)
    return None


def _jpeg_size(data: bytes) -> Optional[tuple[int, int]]:
    """Width and height from the first SOFn marker of a JPEG, None if not found."""
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD9:  # markers without a length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


_LOG_LEVEL_ERROR = 2  # cv::utils::logging::LOG_LEVEL_ERROR


def _opencv_log_level():
    """(get, set) of OpenCV's log level: cv2.utils.logging in 4.12+, cv2.* before; None if neither."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    for mod in (logging, cv2):
        if mod is not None and hasattr(mod, "getLogLevel") and hasattr(mod, "setLogLevel"):
            return mod.getLogLevel, mod.setLogLevel
    return None


def header_size(data: bytes) -> Optional[tuple[int, int]]:
    """(width, height) that a PNG, JPEG or BMP header claims; None for other formats."""
    return _png_size(data[:32]) or _bmp_size(data[:32]) or _jpeg_size(data)


def read_image(path: Union[str, Path], flags: int = cv2.IMREAD_COLOR,
               max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Decode an image file; every failure is one ValueError / FileNotFoundError naming the file.

    FileNotFoundError: the file does not exist. ValueError: it is a folder, cannot be
    opened, claims more than ``max_pixels`` pixels, or is not an image OpenCV can
    decode (damaged, truncated, another format).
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
    size = header_size(data)
    if size is not None:
        w, h = size
        if w == 0 or h == 0:
            raise ValueError(f"cannot decode image {str(p)!r}: its header claims {w}x{h} pixels")
        if w * h > max_pixels:
            raise ValueError(f"image {str(p)!r} claims {w}x{h} pixels, more than the "
                             f"{max_pixels} this reader decodes")
    quiet = _opencv_log_level()
    level = quiet[0]() if quiet else None
    if quiet:
        quiet[1](_LOG_LEVEL_ERROR)  # no "[ WARN] ..." lines from the decoder: our message says it
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        detail = str(exc).strip().splitlines()[-1] if str(exc).strip() else "OpenCV error"
        raise ValueError(f"cannot decode image {str(p)!r}: {detail}") from None
    finally:
        if quiet:
            quiet[1](level)
    if img is None:
        raise ValueError(f"cannot decode image {str(p)!r}: not an image format OpenCV reads, "
                         "or the file is damaged")
    return img
