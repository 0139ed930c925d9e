"""synth-bag ground truth: exact 3D objects, per-view visibility, several drives over one street.

Visibility is checked against the renderer itself: an occluded object rendered alone has
enough pixels, an absent object's "visible" place is visible when the object is put back.
"""
import json

import numpy as np
import pytest

from objcd_ros.cli import main
from objcd_ros.data.synth_bag import DRIVE_GAP_NS, MIN_SIDE, BagConfig, _render, write_demo_bags
from objcd_ros.data.generator import annotate_view
from objcd_ros.data.ground_truth import VISIBILITY, for_stamps
from objcd_ros.data.render import PlacedScene, render_view

CFG = dict(width=192, height=96, live_frames=5, keyframe_spacing=3.0, seed=5, min_area=20)


@pytest.fixture(scope="module")
def two_drives(tmp_path_factory):
    out = tmp_path_factory.mktemp("gt") / "street"
    info = write_demo_bags(out, BagConfig(drives=2, detections=True, **CFG))
    return out, info, json.loads((out / "ground_truth.json").read_text())


def _corners(o):
    c, s = np.array(o["position"]), np.array(o["size"])
    return np.array([c + s * np.array([i, j, k]) / 2 for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])


def test_drives_are_a_day_apart_with_their_own_light_and_path(two_drives):
    out, info, gt = two_drives
    assert [d["name"] for d in gt["drives"]] == ["drive_1", "drive_2"] == gt["bags"]["drives"]
    assert (out / "drive_1").is_dir() and (out / "drive_2").is_dir() and not (out / "drive").exists()
    d1, d2 = gt["drives"]
    assert d2["start_ns"] - d1["start_ns"] == DRIVE_GAP_NS
    assert [f["stamp_ns"] - d1["start_ns"] for f in d1["frames"]] == [f["stamp_ns"] - d2["start_ns"]
                                                                      for f in d2["frames"]]
    assert d1["lighting"] != d2["lighting"] and d1["trajectory"] != d2["trajectory"]
    assert gt["frames"] == d1["frames"]  # what the report scorer reads: drive 1
    poses1 = np.array([f["T_map_cam"] for f in d1["frames"]])
    poses2 = np.array([f["T_map_cam"] for f in d2["frames"]])
    assert np.abs(poses1 - poses2).max() > 0.05
    # the same changes: every object keeps its status in every drive's frames
    status = {o["id"]: o["status"] for o in gt["objects"]}
    for d in gt["drives"]:
        for f in d["frames"]:
            assert f["drive"] == d["name"]
            for o in f["objects"]:
                assert o["status"] == status[o["id"]]
    # a report's stamps pick its drive: a drive-2 record is scored against drive 2's frames
    assert for_stamps(gt, [f["stamp_ns"] for f in d2["frames"][:2]])["frames"] == d2["frames"]
    from objcd_ros.report.changes import evaluate

    f = d2["frames"][-1]
    o = next(o for o in f["objects"] if o["box_live"])
    rec = {"record": "new_object", "id": "n1", "change": True, "status": o["status"], "category": "x",
           "frames": [{"stamp_ns": f["stamp_ns"], "live_box": o["box_live"]}]}
    assert evaluate([rec], gt)["rows"][0]["gt_id"] == o["id"]


def test_drive_one_is_the_single_drive_of_the_same_seed():
    one = _render(BagConfig(**CFG))
    two = _render(BagConfig(drives=2, **CFG))
    for a, b in zip(one.lives, two.lives):
        np.testing.assert_array_equal(a["view"].image, b["view"].image)
        assert a["visibility"] == b["visibility"]
    assert not np.array_equal(two.runs[0]["lives"][0]["view"].image, two.runs[1]["lives"][0]["view"].image)


def test_objects_have_exact_boxes_in_the_map_frame(two_drives):
    _, _, gt = two_drives
    K = np.array(gt["K"])
    by_id = {o["id"]: o for o in gt["objects"]}
    assert len(by_id) == len(gt["objects"]) and all(o["size"] and min(o["size"]) > 0 for o in gt["objects"])
    checked = 0
    for views, box_key in ((gt["keyframes"], "box"), (gt["frames"], "box_live")):
        for v in views:
            T = np.array(v["T_map_cam"])
            for o in v["objects"]:
                if o.get(box_key) is None:
                    continue
                obj = by_id[o["id"]]
                geo = obj["geometry"]["map" if box_key == "box" else "drive"]
                P = (_corners(geo) - T[:3, 3]) @ T[:3, :3]  # into the camera frame
                if P[:, 2].min() <= 0.2:
                    continue
                uv = P[:, :2] / P[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
                x0, y0, x1, y1 = o[box_key]
                # the visible pixels lie inside the projection of the object's 3D box
                assert uv[:, 0].min() - 1 <= x0 and x1 <= uv[:, 0].max() + 1
                assert uv[:, 1].min() - 1 <= y0 and y1 <= uv[:, 1].max() + 1
                checked += 1
    assert checked > 20


def test_every_view_lists_every_object_once(two_drives):
    _, _, gt = two_drives
    ids = sorted(o["id"] for o in gt["objects"])
    status = {o["id"]: o["status"] for o in gt["objects"]}
    assert gt["visibility_states"] == list(VISIBILITY)
    assert gt["visibility_thresholds"] == {"min_area_px": CFG["min_area"], "min_side_px": MIN_SIDE}
    for k in gt["keyframes"]:
        assert sorted(sum(k["visibility"].values(), [])) == ids
        present = {i for i in k["visibility"]["visible"] if status[i] != "APPEARED"}
        assert present == {o["id"] for o in k["objects"]}
    for d in gt["drives"]:
        for f in d["frames"]:
            assert sorted(sum(f["visibility"].values(), [])) == ids
            present = {i for i in f["visibility"]["visible"] if status[i] != "DISAPPEARED"}
            assert present == {o["id"] for o in f["objects"] if o["box_live"]}
            assert not {o["id"] for o in f["ignored"]} & present
    counts = {s: sum(len(k["visibility"][s]) for k in gt["keyframes"]) for s in VISIBILITY}
    assert all(counts[s] > 0 for s in VISIBILITY), counts


def _render_ids(d, epoch, T, present):
    placed = PlacedScene(d.truth.placed.arrays, d.truth.placed.instance, present)
    view = render_view(d.scene, epoch, d.K, T, (d.cfg.width, d.cfg.height), np.random.default_rng(0), 0.0, placed)
    return annotate_view(view.instances, d.cfg.min_area, MIN_SIDE)


def test_occluded_and_absent_objects_against_the_renderer():
    """Occluded: rendered alone it is annotated. An absent object's visible place: put back, annotated."""
    d = _render(BagConfig(**CFG))
    pl = d.truth.placed
    occluded = absent_seen = 0
    for epoch, views in ((0, d.keys), (1, d.lives)):
        for v in views:
            vis = v["visibility"]
            for iid in vis["occluded"][:4]:
                if d.scene.slot(iid).categories[epoch] is None:
                    continue
                alone = np.vstack([pl.present[e] & (pl.instance == iid) for e in (0, 1)])
                assert iid in _render_ids(d, epoch, v["T"], alone).ids
                occluded += 1
            for iid in vis["visible"]:
                if d.scene.slot(iid).categories[epoch] is not None:
                    continue
                back = pl.present.copy()  # the view's epoch plus the absent object's other-epoch geometry
                back[epoch] |= pl.present[1 - epoch] & (pl.instance == iid)
                assert iid in _render_ids(d, epoch, v["T"], back).ids
                absent_seen += 1
    assert occluded > 3 and absent_seen > 0


def test_cli_drives(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["synth-bag", "--out", str(out), "--size", "96x48", "--live-frames", "2", "--drives", "3"]) == 0
    assert "drive_3" in capsys.readouterr().out
    gt = json.loads((out / "ground_truth.json").read_text())
    assert len(gt["drives"]) == 3 and all((out / f"drive_{k}").is_dir() for k in (1, 2, 3))
    assert main(["synth-bag", "--out", str(tmp_path / "x"), "--drives", "2", "--single"]) == 1
    assert main(["synth-bag", "--out", str(tmp_path / "y"), "--drives", "0"]) == 1
    err = capsys.readouterr().err
    assert "--drives" in err and "drives must be" in err and "Traceback" not in err


def test_single_drive_layout_unchanged(tmp_path):
    info = write_demo_bags(tmp_path / "one", BagConfig(**{**CFG, "live_frames": 2}))
    gt = json.loads(open(info["sidecar"]).read())
    assert (tmp_path / "one" / "drive").is_dir() and gt["bags"] == {"map": "map", "drive": "drive"}
    assert [d["name"] for d in gt["drives"]] == ["drive"] and gt["frames"] == gt["drives"][0]["frames"]
