"""On-disk format: writer/loader round trip, the validator on broken inputs, the CLI."""
import json
import shutil

import cv2
import numpy as np
import pytest

from objcd_ros.cli import main
from objcd_ros.data import DatasetWriter, SynthConfig, generate_location, load_dataset, validate_dataset

CFG = SynthConfig(width=192, height=96, min_area=15)


@pytest.fixture(scope="module")
def generated():
    return [s for loc in range(2) for s in generate_location(5, loc, (1, 3), CFG)]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, generated):
    root = tmp_path_factory.mktemp("ds")
    with DatasetWriter(root, generator={"test": True}, with_depth=True) as w:
        for s in generated:
            w.write(s)
    return root


@pytest.fixture
def broken(tmp_path, dataset_dir):
    """A fresh copy to corrupt, and helpers to edit one record."""
    root = tmp_path / "broken"
    shutil.copytree(dataset_dir, root)
    index = root / "pairs.jsonl"

    def edit(line_no, fn):
        lines = index.read_text().splitlines()
        rec = json.loads(lines[line_no - 1])
        fn(rec)
        lines[line_no - 1] = json.dumps(rec)
        index.write_text("\n".join(lines) + "\n")

    return root, edit


def _messages(root):
    return [str(p) for p in validate_dataset(root)]


def test_round_trip(dataset_dir, generated):
    ds = load_dataset(dataset_dir)
    assert len(ds) == len(generated)
    for a, b in zip(generated, ds):
        assert a.pair_id == b.pair_id and a.set_id == b.set_id and a.scene_id == b.scene_id
        for f in ("image0", "image1", "boxes0", "boxes1", "labels0", "labels1", "changed0", "changed1",
                  "matches", "ids0", "ids1", "instances0", "instances1", "change_mask0", "change_mask1"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        for f in ("K0", "K1", "T_0to1", "F"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-6, err_msg=f)
        known = b.depth0 > 0  # millimetres; 0 = unknown (sky or beyond 65.535 m)
        assert known.mean() > 0.5
        np.testing.assert_allclose(a.depth0[known], b.depth0[known], atol=6e-4)
        assert np.all(a.depth0[~known] == 0) or np.all((a.depth0[~known] == 0) | (a.depth0[~known] > 65.5))
        assert b.categories == a.categories
        assert b.meta["pose_offset"] == a.meta["pose_offset"]
    assert ds.select([3]) == [i for i, s in enumerate(generated) if s.set_id == 3]


def test_generated_dataset_is_valid(dataset_dir):
    assert _messages(dataset_dir) == []


def test_minimal_user_data_without_optional_fields(tmp_path):
    img = np.full((60, 80, 3), 127, np.uint8)
    (tmp_path / "im").mkdir()
    cv2.imwrite(str(tmp_path / "im/a.png"), img)
    cv2.imwrite(str(tmp_path / "im/b.png"), img)
    K = [[70.0, 0, 40], [0, 70.0, 30], [0, 0, 1]]
    rec = {"id": "p1", "views": [
        {"image": "im/a.png", "size": [80, 60], "K": K,
         "objects": [{"category": "car", "box": [1, 2, 30, 40], "changed": False}]},
        {"image": "im/b.png", "size": [80, 60], "K": K,
         "objects": [{"category": "car", "box": [5, 2, 34, 40], "changed": False},
                     {"category": "bench", "box": [40, 30, 60, 50], "changed": True}]}],
           "matches": [[0, 0]]}
    (tmp_path / "pairs.jsonl").write_text(json.dumps(rec) + "\n")
    assert _messages(tmp_path) == []
    s = load_dataset(tmp_path)[0]
    assert s.instances0 is None and s.T_0to1 is None and s.F is None
    np.testing.assert_array_equal(s.labels1, [6, 7])
    np.testing.assert_array_equal(s.match_changed, [False])
    np.testing.assert_array_equal(s.unmatched()[1], [1])


def test_missing_image(broken):
    root, _ = broken
    (root / "images/000000_s1_0.png").unlink()
    assert any("pairs.jsonl:1: views[0].image: file images/000000_s1_0.png does not exist" in m
               for m in _messages(root))


def test_bad_boxes_categories_and_matches(broken):
    root, edit = broken

    def corrupt(rec):
        objs = rec["views"][1]["objects"]
        objs[0]["box"] = [10, 10, 500, 20]
        objs[1]["category"] = "unicorn"
        objs[2]["box"] = [30, 30, 20, 40]
        rec["matches"].append([999, 0])
        rec["matches"][0] = [rec["matches"][0][0], rec["matches"][1][1]]

    edit(2, corrupt)
    msgs = _messages(root)
    text = "\n".join(msgs)
    assert "pairs.jsonl:2: views[1].objects[0].box: box [10, 10, 500, 20] outside the 192x96 image" in text
    assert "pairs.jsonl:2: views[1].objects[1].category: unknown category 'unicorn'" in text
    assert "pairs.jsonl:2: views[1].objects[2].box: empty box" in text
    assert "index 999 out of range for view 0" in text
    assert "matched twice" in text
    assert "pairs instance" in text
    assert all(m.startswith("pairs.jsonl:2") for m in msgs)


def test_masks_that_disagree_with_boxes(broken):
    root, edit = broken
    cm = root / "changes/000000_s1_1.png"
    img = cv2.imread(str(cm), cv2.IMREAD_UNCHANGED)
    img[:5, :5] = 255 - img[:5, :5]
    cv2.imwrite(str(cm), img)

    def shift_box(rec):
        rec["views"][0]["objects"][0]["box"][0] += 3

    edit(1, shift_box)
    text = "\n".join(_messages(root))
    assert "pairs.jsonl:1: views[1].change_mask: 25 pixels disagree with the changed objects' instance masks" in text
    assert "pairs.jsonl:1: views[0].objects[0].box: box" in text and "differs from its instance mask" in text


def test_geometry_and_json_errors(broken):
    root, edit = broken

    def bad_f(rec):
        rec["F"] = (np.array(rec["F"]) + np.eye(3)).tolist()
        rec["views"][0]["K"] = [[1, 2], [3, 4]]

    edit(2, bad_f)
    with open(root / "pairs.jsonl", "a") as fh:
        fh.write("{not json\n")
    text = "\n".join(_messages(root))
    assert "pairs.jsonl:2: views[0].K: must be a finite 3x3 matrix" in text
    assert "pairs.jsonl:5: invalid JSON" in text

    def bad_f_only(rec):
        rec["F"] = (np.array(rec["F"]) + np.eye(3)).tolist()

    edit(4, bad_f_only)
    assert "pairs.jsonl:4: F: disagrees with the F computed from K0, K1 and T_0to1" in "\n".join(_messages(root))


def test_size_mismatch_and_missing_index(broken):
    root, edit = broken
    edit(1, lambda rec: rec["views"][1].update(size=[100, 50]))
    assert any("views[1].image: image is 192x96, size says 100x50" in m for m in _messages(root))
    (root / "pairs.jsonl").unlink()
    assert _messages(root) == ["pairs.jsonl: missing: the dataset index (one JSON object per line)"]


def test_cli_validate_reports_problems_without_traceback(broken, capsys):
    root, edit = broken
    edit(1, lambda rec: rec.pop("matches"))
    assert main(["validate", str(root)]) == 1
    out, err = capsys.readouterr()
    assert "pairs.jsonl:1: matches: missing" in out and "Traceback" not in out + err
    assert main(["validate", str(root / "nope")]) == 1
    out, err = capsys.readouterr()
    assert "is not a directory" in out and "Traceback" not in out + err


def test_cli_user_errors_are_one_line(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "x"), "--sets", "1,7", "--pairs", "1"]) == 1
    err = capsys.readouterr().err
    assert "error: --sets must be a non-empty subset of 1,2,3,4" in err and "Traceback" not in err
    assert main(["synth", "--out", str(tmp_path / "x"), "--size", "big"]) == 1
    assert "--size must look like 512x256" in capsys.readouterr().err
    assert main(["synth-report", str(tmp_path / "none")]) == 1
    assert "not found" in capsys.readouterr().err


def test_cli_synth_validate_report(tmp_path, capsys):
    out = tmp_path / "d"
    assert main(["synth", "--out", str(out), "--pairs", "3", "--sets", "1,4", "--size", "160x80",
                 "--seed", "2", "--no-progress", "--min-area", "10"]) == 0
    assert "wrote 3 pairs" in capsys.readouterr().out
    recs = [json.loads(x) for x in (out / "pairs.jsonl").read_text().splitlines()]
    assert [r["set"] for r in recs] == [1, 4, 1] and recs[0]["scene"] == recs[1]["scene"]
    assert main(["validate", str(out)]) == 0
    assert main(["synth-report", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| #1 | 2 |" in text and "| #4 | 1 |" in text and "| traffic_sign |" in text
    # refuses to overwrite an existing dataset
    assert main(["synth", "--out", str(out), "--pairs", "1", "--no-progress"]) == 1
    assert "exists" in capsys.readouterr().err
