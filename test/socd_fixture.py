"""A small dataset in the SOCD / CARLA-OBJCD layout of the authors' dataset tools, for tests.

    ROOT/annotations/{split}{vp}.json        {"images": [old, new, ...]} (one pair_id per old/new)
    ROOT/images/{split}{vp}/NNNN_{old,new}_rgb.png
    ROOT/instmasks/{split}{vp}/NNNN_{old,new}_inst_processed.png   (RGB: id = R*65536 + G*256 + B)

Every case their loader handles is in viewpoint set 1 (see ``PAIRS``): matched unchanged,
matched changed, matched with only one side flagged (unchanged for them), unmatched on
either side (changed: removed / added; unchanged: out of view), all-zero boxes, objects of
CARLA tags that are not SOCD classes, a pair without any SOCD object (dropped on import),
masks present, absent and inconsistent with the boxes.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

W, H = 192, 112
Z = [0, 0, 0, 0]
BASE_ID = 70000  # > 16 bits: the RGB decoding matters


def ann(k, cat, old_box, new_box, match, old_changed=False, new_changed=None):
    """(old annotation, new annotation) of object k (boxes xywh, Z = not in this view)."""
    new_changed = old_changed if new_changed is None else new_changed
    a0 = {"id": BASE_ID + 2 * k, "bbox": old_box, "category_id": cat, "match": match, "match_id": k,
          "is_changed": old_changed}
    a1 = {"id": BASE_ID + 2 * k + 1 if not match else BASE_ID + 2 * k, "bbox": new_box, "category_id": cat,
          "match": match, "match_id": k, "is_changed": new_changed}
    return a0, a1


# per viewpoint set: list of pairs (pair_id, masks "both" | "none" | "bad_new", objects)
PAIRS = {
    1: [
        (100, "both", [ann(0, 10, [10, 20, 40, 30], [14, 22, 40, 30], True),                # car, same
                       ann(1, 5, [60, 10, 8, 60], [64, 12, 8, 60], True, True),              # pole, replaced
                       ann(2, 1, [80, 30, 50, 50], Z, False, True),                          # building removed
                       ann(3, 12, Z, [140, 20, 20, 20], False, True),                        # sign added
                       ann(4, 10, [150, 70, 30, 20], Z, False, False),                       # car out of view
                       ann(5, 4, [5, 80, 10, 20], [6, 80, 10, 20], True),                    # pedestrian: not SOCD
                       ann(6, 10, Z, Z, False)]),                                            # nowhere
        (101, "none", [ann(0, 4, [5, 5, 20, 40], [5, 5, 20, 40], True),                      # only non-SOCD tags
                       ann(1, 10, Z, Z, False)]),
        (102, "none", [ann(0, 12, Z, [30, 30, 16, 16], False, True),                         # old view empty
                       ann(1, 7, [0, 90, 192, 22], [0, 90, 192, 22], True)]),                # road line: not SOCD
        (103, "bad_new", [ann(0, 10, [20, 40, 60, 40], [30, 40, 60, 40], True, True, False),  # one side changed
                          ann(1, 5, [120, 10, 10, 70], [118, 10, 10, 70], True)]),
    ],
    2: [
        (100, "both", [ann(0, 10, [10, 20, 40, 30], [40, 22, 30, 24], True),
                       ann(1, 1, [80, 30, 50, 50], Z, False, True)]),
    ],
}
KEPT = {1: [100, 102, 103], 2: [100]}  # pairs the authors' loader keeps for split test


def _colour(k: int) -> tuple:
    rng = np.random.default_rng(1000 + k)
    return tuple(int(v) for v in rng.integers(40, 255, 3))


def _background(pid: int, side: str) -> np.ndarray:
    """A rendered street (3D: F is estimable); the new view from a camera 0.6 m to the side."""
    from objcd_ros.geometry.synthetic import intrinsics, pose, render, street_scene

    T = np.eye(4) if side == "old" else pose(yaw_deg=4.0, t=(0.6, 0.1, 0.4))
    return render(street_scene(np.random.default_rng(pid)), intrinsics(W, H, 90.0), T, (W, H))


def _draw(entry_anns, bg) -> tuple:
    img = bg.copy()
    inst = np.zeros((H, W, 3), np.uint8)
    for a in entry_anns:
        x, y, w, h = (int(v) for v in a["bbox"])
        if w == 0 and h == 0:
            continue
        img[y:y + h, x:x + w] = _colour(a["match_id"] * 7 + a["category_id"] + (50 if a["is_changed"] else 0))
        i = a["id"]
        inst[y:y + h, x:x + w] = (i & 255, (i >> 8) & 255, (i >> 16) & 255)  # BGR order: R is channel 2
    return img, inst


def make_socd(root: Path, split: str = "test") -> Path:
    """Write the fixture under ``root``; returns it."""
    for vp, pairs in PAIRS.items():
        images = []
        for pid, masks, objs in pairs:
            for side, which in (("old", 0), ("new", 1)):
                anns = [o[which] for o in objs]
                rel = f"images/{split}{vp}/{pid:04d}_{side}_rgb.png"
                img, inst = _draw(anns, _background(pid, side))
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / rel), img)
                if masks == "both" or (masks == "bad_new" and side == "old"):
                    ip = root / "instmasks" / f"{split}{vp}" / f"{pid:04d}_{side}_inst_processed.png"
                    ip.parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(ip), inst)
                elif masks == "bad_new":  # a mask whose objects sit 5 px away from their boxes
                    ip = root / "instmasks" / f"{split}{vp}" / f"{pid:04d}_{side}_inst_processed.png"
                    cv2.imwrite(str(ip), np.roll(inst, 5, axis=1))
                images.append({"pair_id": pid, "path": rel, "annotations": anns})
        (root / "annotations").mkdir(parents=True, exist_ok=True)
        (root / "annotations" / f"{split}{vp}.json").write_text(json.dumps({"images": images}))
    return root
