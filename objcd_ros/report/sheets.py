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
    """sensor_msgs/Image (rgb8, bgr8, mono8, rgba8, bgra8) or CompressedImage -> BGR uint8 (ValueError otherwise)."""
    import cv2

    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError("undecodable compressed image")
        return img
    ch = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}.get(msg.encoding)
    if ch is None:
        raise ValueError(f"unsupported encoding {msg.encoding!r}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * ch or buf.size < step * h:
        raise ValueError("image data shorter than height * step")
    img = buf[: step * h].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if ch == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    code = {"rgb8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGR, "bgra8": cv2.COLOR_BGRA2BGR}.get(msg.encoding)
    return cv2.cvtColor(img, code) if code is not None else img.copy()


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


def _caption(text: str, width: int, colour=(255, 255, 255)) -> np.ndarray:
    import cv2

    bar = np.zeros((22, width, 3), np.uint8)
    cv2.putText(bar, text[: width // 7], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return bar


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
        ns, kns, lbox, kbox = f["stamp_ns"], r.get("keyframe_stamp_ns"), f.get("live_box"), r.get("keyframe_box")
        tiles = [_crop(keys.get(kns), kbox), _crop(kmask.get(ns), kbox), _crop(live.get(ns), lbox),
                 _crop(lmask.get(ns), lbox)]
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
