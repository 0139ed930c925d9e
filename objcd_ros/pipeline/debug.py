"""The debug view of one result: keyframe (left) and live frame (right) side by side,
boxes coloured by status, lines between matched objects, a legend. numpy/OpenCV only."""
from __future__ import annotations

from typing import Any, Dict, Tuple

import cv2
import numpy as np

from ..model.status import ChangeStatus

#: BGR colour per status
COLOURS: Dict[ChangeStatus, Tuple[int, int, int]] = {
    ChangeStatus.UNKNOWN: (255, 255, 255),
    ChangeStatus.UNCHANGED: (80, 200, 80),
    ChangeStatus.CHANGED: (0, 165, 255),
    ChangeStatus.APPEARED: (255, 160, 0),
    ChangeStatus.DISAPPEARED: (60, 60, 230),
    ChangeStatus.OUT_OF_VIEW: (160, 160, 160),
}


def _box(img: np.ndarray, b: Any, colour: Tuple[int, int, int], dx: int) -> None:
    x0, y0, x1, y1 = (int(round(float(v))) for v in b)
    cv2.rectangle(img, (x0 + dx, y0), (x1 + dx, y1), colour, 2)


def render_debug(result: Any, live_bgr: np.ndarray, keyframe_bgr: np.ndarray, f_source: str = "") -> np.ndarray:
    """RGB uint8 (max(h0, h1) + legend, w0 + w1, 3) image of a ``ChangeResult``."""
    return np.ascontiguousarray(render_debug_bgr(result, live_bgr, keyframe_bgr, f_source)[:, :, ::-1])


def encode_debug(bgr: np.ndarray, ext: str = ".jpg", jpeg_quality: int = 80) -> bytes:
    """The debug view encoded as JPEG (``jpeg_quality`` 1..100) or PNG (``ext=".png"``)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, bgr, params)
    if not ok:
        raise ValueError(f"OpenCV cannot encode the debug view as {ext}")
    return buf.tobytes()


def render_debug_bgr(result: Any, live_bgr: np.ndarray, keyframe_bgr: np.ndarray, f_source: str = "") -> np.ndarray:
    """BGR uint8 debug view: keyframe left, live right, boxes by status, match lines, legend."""
    h0, w0 = keyframe_bgr.shape[:2]
    h1, w1 = live_bgr.shape[:2]
    legend_h = 22
    H = max(h0, h1)
    canvas = np.zeros((H + legend_h, w0 + w1, 3), np.uint8)
    canvas[:h0, :w0] = keyframe_bgr
    canvas[:h1, w0:] = live_bgr
    for ch in result.changes:
        colour = COLOURS.get(ch.status, COLOURS[ChangeStatus.UNKNOWN])
        if ch.keyframe_box is not None:
            _box(canvas, ch.keyframe_box, colour, 0)
        if ch.live_box is not None:
            _box(canvas, ch.live_box, colour, w0)
        if ch.keyframe_box is not None and ch.live_box is not None:
            kb, lb = np.asarray(ch.keyframe_box, float), np.asarray(ch.live_box, float)
            p0 = (int((kb[0] + kb[2]) / 2), int((kb[1] + kb[3]) / 2))
            p1 = (int((lb[0] + lb[2]) / 2) + w0, int((lb[1] + lb[3]) / 2))
            cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
    x = 4
    for st in (ChangeStatus.UNCHANGED, ChangeStatus.CHANGED, ChangeStatus.APPEARED, ChangeStatus.DISAPPEARED,
               ChangeStatus.OUT_OF_VIEW):
        label = f"{st.name.lower()} {result.count(st)}"
        cv2.rectangle(canvas, (x, H + 5), (x + 12, H + 17), COLOURS[st], -1)
        cv2.putText(canvas, label, (x + 15, H + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        x += 20 + 8 * len(label)
    if f_source:
        cv2.putText(canvas, f"F: {f_source}", (x, H + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return canvas
