"""Contact sheet rows: the whole title, a DISAPPEARED object's live tile is its keyframe box region
(not the whole frame), an APPEARED object's keyframe tiles are placeholders (not the whole mask)."""
from __future__ import annotations

import numpy as np

from objcd_ros.report.sheets import TILE, _caption, _crop, _placeholder, _wrap, row_tiles


def _images():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (120, 200, 3), np.uint8)
    mask = np.zeros((120, 200, 3), np.uint8)
    mask[10:14, 150:160] = 255  # another object's mask pixels: "specks" when the whole mask is shown
    mask[60:90, 20:60] = 255
    return img, mask


def test_disappeared_shows_the_keyframe_box_region_of_the_live_frame():
    img, mask = _images()
    live = img[:, ::-1].copy()
    rec = {"status": "DISAPPEARED", "keyframe_box": [20, 60, 60, 90]}
    tiles = row_tiles(rec, {"live_box": None}, img, mask, live, mask)
    assert np.array_equal(tiles[0], _crop(img, rec["keyframe_box"]))
    whole, region = _crop(live, None), _crop(live, rec["keyframe_box"])
    body = slice(0, TILE - 16)  # above the "keyframe box" label
    assert np.array_equal(tiles[2][body], region[body]) and not np.array_equal(tiles[2][body], whole[body])


def test_appeared_has_placeholders_on_the_keyframe_side_not_the_whole_mask():
    img, mask = _images()
    rec = {"status": "APPEARED", "keyframe_box": None}
    tiles = row_tiles(rec, {"live_box": [20, 60, 60, 90]}, None, mask, img, mask)
    assert np.array_equal(tiles[0], _placeholder("no keyframe object"))
    assert np.array_equal(tiles[1], _placeholder("no keyframe object"))
    assert not np.array_equal(tiles[1], _crop(mask, None))
    assert np.array_equal(tiles[2], _crop(img, [20, 60, 60, 90]))


def test_the_title_is_wrapped_not_cut():
    text = "CHANGED traffic_sign 4/5 votes, live 1234.5 s, map_camera_optical_frame@1700000000.000000000/17 " * 2
    lines = _wrap(text, 4 * TILE // 7)
    assert " ".join(lines).split() == text.split()  # every word is there
    bar = _caption(text, 4 * TILE)
    assert bar.shape[0] == 20 * len(lines) + 4 and len(lines) >= 2
