"""``objcd report``: a human summary of a change report and PNG contact sheets (no rclpy).

A contact sheet row shows, for one confirmed change, the keyframe crop, the keyframe
change mask, the live crop and the live change mask (the live frame is the last one
that agreed with the confirmed status). Images come from the bags named in the
report header: keyframe images from the map bag, live images from the drive bag,
masks from the output bag, all looked up by header stamp.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Optional

import numpy as np

TILE = 160  # px, side of one tile
_COLOURS = {"CHANGED": (0, 165, 255), "DISAPPEARED": (0, 0, 255), "APPEARED": (0, 200, 0), "UNCHANGED": (200, 200, 200)}


def image_to_bgr(msg: Any) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, mono8, rgba8, bgra8) or CompressedImage -> BGR uint8 (ValueError otherwise);
    the message converters' own checks (sizes before decoding, ``max_image_pixels``)."""
    from ..pipeline.messages import any_image_to_bgr

    return np.ascontiguousarray(any_image_to_bgr(msg))


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def load_images(bag: str | Path, topic: str, stamps: set[int]) -> dict[int, np.ndarray]:
    """BGR images of ``topic`` whose header stamp is in ``stamps`` (missing ones are left out)."""
    from ..bags.reader import BagReader

    out: dict[int, np.ndarray] = {}
    if not stamps or not bag or not Path(bag).exists():
        return out
    with BagReader(bag, [topic]) as r:
        if topic not in r.topics:
            return out
        for m in r.messages():
            if m.timestamp not in stamps and len(stamps) == len(out):
                break
            try:
                msg = r.deserialize(m)
                ns = _stamp_ns(msg)
                if ns in stamps and ns not in out:
                    out[ns] = image_to_bgr(msg)
            except ValueError:
                continue
    return out


def _crop(img: Optional[np.ndarray], box: Optional[list[float]], margin: float = 0.25) -> np.ndarray:
    """A TILE x TILE tile of ``box`` (with margin) of ``img``; the whole image when box is None; grey if no image."""
    import cv2

    if img is None:
        return np.full((TILE, TILE, 3), 64, np.uint8)
    h, w = img.shape[:2]
    if box is not None:
        x0, y0, x1, y1 = box
        mx, my = margin * (x1 - x0) + 2, margin * (y1 - y0) + 2
        x0, y0 = int(max(0, x0 - mx)), int(max(0, y0 - my))
        x1, y1 = int(min(w, x1 + mx)), int(min(h, y1 + my))
        if x1 > x0 and y1 > y0:
            img = img[y0:y1, x0:x1]
    s = TILE / max(img.shape[:2])
    small = cv2.resize(img, (max(1, int(img.shape[1] * s)), max(1, int(img.shape[0] * s))),
                       interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_NEAREST)
    tile = np.zeros((TILE, TILE, 3), np.uint8)
    y, x = (TILE - small.shape[0]) // 2, (TILE - small.shape[1]) // 2
    tile[y:y + small.shape[0], x:x + small.shape[1]] = small
    return tile


def _placeholder(text: str) -> np.ndarray:
    """A grey tile saying why there is no image (e.g. no keyframe object for APPEARED)."""
    import cv2

    tile = np.full((TILE, TILE, 3), 64, np.uint8)
    for i, line in enumerate(_wrap(text, TILE // 7)):
        cv2.putText(tile, line, (6, TILE // 2 - 8 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (220, 220, 220), 1,
                    cv2.LINE_AA)
    return tile


def _wrap(text: str, chars: int) -> list[str]:
    """``text`` in lines of at most ``chars`` characters (words kept whole where they fit)."""
    import textwrap

    return textwrap.wrap(text, max(8, chars), break_long_words=True) or [""]


def _caption(text: str, width: int, colour=(255, 255, 255)) -> np.ndarray:
    """A title bar with all of ``text``, wrapped onto as many 20 px lines as it needs."""
    import cv2

    lines = _wrap(text, width // 7)
    bar = np.zeros((20 * len(lines) + 4, width, 3), np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(bar, line, (4, 16 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return bar


def row_tiles(rec: dict[str, Any], frame: dict[str, Any], key: Optional[np.ndarray], key_mask: Optional[np.ndarray],
              live: Optional[np.ndarray], live_mask: Optional[np.ndarray]) -> list[np.ndarray]:
    """The four tiles of one change: keyframe crop, keyframe mask, live crop, live mask.

    An object with no counterpart shows the same region of the other view: a DISAPPEARED
    object's keyframe box on the live frame (where it was), not the whole frame; an
    APPEARED object (no keyframe object) gets labelled placeholders, not the whole mask."""
    kbox, lbox = rec.get("keyframe_box"), frame.get("live_box")
    if kbox is None and lbox is None:
        return [_placeholder("no box")] * 4
    if kbox is None:
        key_tiles = [_placeholder("no keyframe object"), _placeholder("no keyframe object")]
    else:
        key_tiles = [_crop(key, kbox), _crop(key_mask, kbox)]
    box = lbox if lbox is not None else kbox  # DISAPPEARED: where the keyframe object was
    live_tiles = [_crop(live, box), _crop(live_mask, box)]
    if lbox is None:
        for t in live_tiles:
            _label(t, "keyframe box")
    return key_tiles + live_tiles


def _label(tile: np.ndarray, text: str) -> None:
    import cv2

    cv2.putText(tile, text, (4, TILE - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 255, 255), 1, cv2.LINE_AA)


def _agreeing_frame(rec: dict[str, Any]) -> Optional[dict[str, Any]]:
    return next((f for f in reversed(rec["frames"]) if f["status"] == rec["status"]), None)


def write_contact_sheets(header: dict[str, Any], records: list[dict[str, Any]], out_dir: str | Path,
                         max_rows: int = 60) -> list[Path]:
    """One PNG per confirmed change plus ``contact_sheet.png`` with all rows; returns the files written."""
    import cv2

    changes = [r for r in records if r.get("change")][:max_rows]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not changes:
        return []
    topics = header.get("topics", {})
    live_stamps = {f["stamp_ns"] for r in changes if (f := _agreeing_frame(r))}
    key_stamps = {r["keyframe_stamp_ns"] for r in changes if r.get("keyframe_stamp_ns")}
    live = load_images(header.get("drive_bag", ""), topics.get("live_image", ""), live_stamps)
    keys = load_images(header.get("map_bag", ""), topics.get("keyframe_image", ""), key_stamps)
    lmask = load_images(header.get("output_bag", ""), topics.get("change_mask", ""), live_stamps)
    kmask = load_images(header.get("output_bag", ""), topics.get("keyframe_change_mask", ""), live_stamps)
    rows, files = [], []
    for r in changes:
        f = _agreeing_frame(r) or r["frames"][-1]
        ns, kns = f["stamp_ns"], r.get("keyframe_stamp_ns")
        tiles = row_tiles(r, f, keys.get(kns), kmask.get(ns), live.get(ns), lmask.get(ns))
        row = np.concatenate(tiles, axis=1)
        text = (f"{r['status']} {r['category']} {r['agreements']}/{r['observations']} votes, live {ns / 1e9:.1f} s, "
                f"{r['id']}")
        row = np.concatenate([_caption(text, row.shape[1], _COLOURS.get(r["status"], (255, 255, 255))), row])
        name = out / f"change_{len(files):03d}_{r['id'].replace('/', '_').replace('#', '_')}.png"
        cv2.imwrite(str(name), row)
        files.append(name)
        rows.append(row)
    legend = _caption("keyframe crop | keyframe mask | live crop | live mask", rows[0].shape[1])
    sheet = out / "contact_sheet.png"
    cv2.imwrite(str(sheet), np.concatenate([legend, *rows]))
    return [sheet, *files]


def format_summary(header: dict[str, Any], records: list[dict[str, Any]],
                   evaluation: Optional[dict[str, Any]] = None, max_lines: int = 25) -> str:
    """The human-readable summary of a report (and of its ground-truth evaluation)."""
    kinds = Counter(r["record"] for r in records)
    conf = Counter(r["status"] for r in records if r["confirmed"])
    t0 = min((r["first_stamp_ns"] for r in records), default=0)
    lines = [f"change report: {header.get('frames', '?')} frames, {kinds.get('map_object', 0)} map objects, "
             f"{kinds.get('new_object', 0)} new objects; a status is confirmed by >= {header.get('k')} of the last "
             f"{header.get('n')} observations (OUT_OF_VIEW does not vote)",
             "confirmed: " + (", ".join(f"{s} {n}" for s, n in sorted(conf.items())) or "none")
             + f"; unconfirmed: {sum(1 for r in records if not r['confirmed'])}"]
    changes = [r for r in records if r.get("change")]
    if changes:
        lines.append(f"confirmed changes ({len(changes)}; t in s from the first observation):")
        for r in changes[:max_lines]:
            box = r["keyframe_box"] if r["record"] == "map_object" else next(
                (f["live_box"] for f in reversed(r["frames"]) if f.get("live_box")), None)
            where = "keyframe box" if r["record"] == "map_object" else "live box"
            lines.append(f"  {r['status']:<11} {r['category']:<13} {r['agreements']}/{r['observations']} votes "
                         f"t {(r['first_stamp_ns'] - t0) / 1e9:.1f}-{(r['last_stamp_ns'] - t0) / 1e9:.1f}  "
                         f"{where} {[int(v) for v in box] if box else None}  {r['id']}")
        if len(changes) > max_lines:
            lines.append(f"  ... and {len(changes) - max_lines} more (all of them in the report file)")
    if evaluation:
        def pct(v):
            return "n/a" if v is None else f"{100 * v:.0f} %"
        e = evaluation
        lines.append(f"against the ground truth: precision {pct(e['precision'])}, recall {pct(e['recall'])} "
                     f"({e['predicted_changes']} confirmed changes, {e['true_changes']} truly changed objects "
                     f"{dict(sorted(e['truth_by_status'].items()))}); with the exact status: precision "
                     f"{pct(e['status_precision'])}, recall {pct(e['status_recall'])}")
    return "\n".join(lines)
