"""SOCD / CARLA-OBJCD in and out: `objcd import socd` on a fixture in the authors' format,
`objcd validate`, `objcd train` and `objcd eval` on the result, `objcd eval --export-socd`
read back with the rules of their COCO tools, and the COCO-style change metrics."""
from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from socd_fixture import BASE_ID, KEPT, make_socd  # noqa: E402

from objcd_ros.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("socd")
    src = make_socd(tmp / "socd")
    out = tmp / "ours"
    assert main(["import", "socd", str(src), "--split", "test", "--viewpoint", "1,2", "--out", str(out)]) == 0
    return src, out


def _records(out: Path) -> list:
    return [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]


def test_import_keeps_what_their_loader_keeps_and_validates(imported, capsys):
    src, out = imported
    assert main(["validate", str(out)]) == 0
    assert "ok" in capsys.readouterr().out
    recs = _records(out)
    assert [(r["set"], r["socd"]["pair_id"]) for r in recs] == [(vp, p) for vp, ps in KEPT.items() for p in ps]
    assert [r["socd"]["image_ids"] for r in recs] == [[0, 1], [2, 3], [4, 5], [0, 1]]  # 2k / 2k+1 per set
    assert json.loads((out / "dataset.json").read_text())["categories"] == ["building", "pole", "car", "traffic_sign"]
    a = recs[0]  # pair 100 of set 1: every kind of object
    v0, v1 = (v["objects"] for v in a["views"])
    assert [(o["category"], o["changed"], o.get("reason")) for o in v0] == [
        ("car", False, None), ("pole", True, None), ("building", True, "removed"), ("car", False, "out_of_view")]
    assert [(o["category"], o["changed"], o.get("reason")) for o in v1] == [
        ("car", False, None), ("pole", True, None), ("traffic_sign", True, "added")]
    assert a["matches"] == [[0, 0], [1, 1]]
    assert v0[0]["box"] == [10.0, 20.0, 50.0, 50.0] and v1[2]["box"] == [140.0, 20.0, 160.0, 40.0]  # xywh -> xyxy
    assert a["T_0to1"] is None  # no poses in SOCD; F is estimated from the images (unit norm, rank 2)
    assert all(r["F"] is not None and r["socd"]["F_source"] == "estimated" for r in recs)
    F = np.array(a["F"])
    assert np.linalg.norm(F) == pytest.approx(1.0) and np.linalg.svd(F)[1][2] < 1e-6
    K = np.array(a["views"][0]["K"])
    assert K[0, 0] == pytest.approx(96.0) and K[0, 2] == 96.0 and K[1, 2] == 56.0  # 90 deg FOV, 192 px wide
    # instance maps: 24-bit RGB ids decoded, renumbered to 16 bits, matched objects share an id
    inst = cv2.imread(str(out / a["views"][0]["instances"]), cv2.IMREAD_UNCHANGED)
    assert inst.dtype == np.uint16 and sorted(np.unique(inst).tolist()) == [0] + [o["id"] for o in v0]
    assert v0[0]["socd_id"] == BASE_ID and v0[0]["id"] == v1[0]["id"]
    cm = cv2.imread(str(out / a["views"][0]["change_mask"]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(cm > 0, np.isin(inst, [o["id"] for o in v0 if o["changed"]]))
    b = recs[1]  # pair 102: old view has no SOCD object (a road, tag 7), no masks
    assert b["views"][0]["objects"] == [] and "instances" not in b["views"][0]
    assert [(o["category"], o["reason"]) for o in b["views"][1]["objects"]] == [("traffic_sign", "added")]
    c = recs[2]  # pair 103: only one side flagged -> unchanged (their rule); new mask is 5 px off -> not used
    assert [o["changed"] for v in c["views"] for o in v["objects"]] == [False, False, False, False]
    assert "instances" in c["views"][0] and "instances" not in c["views"][1]
    from objcd_ros.data import load_dataset

    ds = load_dataset(out)
    s = ds[0]
    assert s.image0.shape == (112, 192, 3) and s.reasons0[2] == "removed" and s.changed1.tolist() == [False, True, True]


def test_import_statistics_and_bad_input(imported, tmp_path, capsys):
    src, _ = imported
    assert main(["import", "socd", str(src), "--viewpoint", "1", "--out", str(tmp_path / "o")]) == 0
    text = capsys.readouterr().out
    assert "4 read, 3 kept, 1 without objects" in text and "unknown_category 4" in text
    assert "inconsistent 1" in text and "absent 2" in text
    # a train split keeps only pairs with objects in both views (their loader): pair 102 goes too
    make_socd(tmp_path / "tr", split="train")
    assert main(["import", "socd", str(tmp_path / "tr"), "--split", "train", "--viewpoint", "1",
                 "--out", str(tmp_path / "tro"), "--no-estimate-f"]) == 0
    assert "4 read, 2 kept" in capsys.readouterr().out
    assert [r["socd"]["pair_id"] for r in _records(tmp_path / "tro")] == [100, 103]
    assert all(r["F"] is None for r in _records(tmp_path / "tro"))
    # bad input: one line naming the file, exit 1
    bad = tmp_path / "bad"
    make_socd(bad)
    f = bad / "annotations" / "test1.json"
    data = json.loads(f.read_text())
    data["images"][1]["pair_id"] = 999
    f.write_text(json.dumps(data))
    cases = [(["--viewpoint", "1"], "pair ids 100 and 999"), (["--viewpoint", "3"], "annotation file not found"),
             (["--viewpoint", "1,7"], "--viewpoint must be"), (["--split", "dev"], "split must be one of")]
    for extra, msg in cases:
        assert main(["import", "socd", str(bad), "--out", str(tmp_path / "x"), *extra]) == 1
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1 and "Traceback" not in err, err
    data["images"][1]["pair_id"] = 100
    data["images"][1]["annotations"][0]["bbox"] = [1, 2, "x", 4]
    f.write_text(json.dumps(data))
    assert main(["import", "socd", str(bad), "--viewpoint", "1", "--out", str(tmp_path / "y")]) == 1
    assert "bbox must be [x, y, w, h] numbers" in capsys.readouterr().err
    data["images"][1]["annotations"][0]["bbox"] = [14, 22, 40, 30]
    data["images"][1]["annotations"][0]["match_id"] = 55
    f.write_text(json.dumps(data))
    assert main(["import", "socd", str(bad), "--viewpoint", "1", "--out", str(tmp_path / "z")]) == 1
    assert "match_id 0 (old) != 55 (new)" in capsys.readouterr().err


# ---------------------------------------------------------------- their result format, read back
def load_res(gt: dict, results: list) -> list:
    """The checks and fill-ins of COCO.loadRes for bbox results (pycocotools / their copy)."""
    assert isinstance(results, list), "results in not an array of objects"
    ids = {img["id"] for img in gt["images"]}
    assert {r["image_id"] for r in results} <= ids, "Results do not correspond to current coco set"
    out = []
    for k, r in enumerate(results):
        assert set(r) == {"image_id", "category_id", "bbox", "score"}
        assert isinstance(r["image_id"], int) and isinstance(r["category_id"], int)
        assert len(r["bbox"]) == 4 and r["bbox"][2] > 0 and r["bbox"][3] > 0
        assert isinstance(r["score"], float) and 0.0 <= r["score"] <= 1.0
        out.append(dict(r, area=r["bbox"][2] * r["bbox"][3], id=k + 1, iscrowd=0))
    return out


def _iou_xywh(a, b) -> float:
    ax2, ay2, bx2, by2 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw, ih = max(0.0, min(ax2, bx2) - max(a[0], b[0])), max(0.0, min(ay2, by2) - max(a[1], b[1]))
    inter = iw * ih
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def their_counts(gt: dict, dets: list, cat: int, lo: float, hi: float) -> tuple:
    """(tp, fp, n_gt) of one category and area range by the COCOObjcdEval rules at IoU 0.5
    (greedy by score, best IoU, in-range ground truth first; ignored gt / out-of-range unmatched dets
    neither count)."""
    tp = fp = n = 0
    for img in gt["images"]:
        g = [a for a in gt["annotations"] if a["image_id"] == img["id"] and a["category_id"] == cat]
        d = sorted((x for x in dets if x["image_id"] == img["id"] and x["category_id"] == cat),
                   key=lambda x: -x["score"])[:100]
        ign = [not (lo <= a["area"] <= hi) for a in g]
        order = sorted(range(len(g)), key=lambda i: ign[i])
        n += sum(not i for i in ign)
        used = set()
        for x in d:
            best, m = 0.5, None
            for i in order:
                if i in used:
                    continue
                if m is not None and not ign[m] and ign[i]:
                    break
                v = _iou_xywh(x["bbox"], g[i]["bbox"])
                if v >= best:
                    best, m = v, i
            if m is not None:
                used.add(m)
                tp += not ign[m]
            elif lo <= x["area"] <= hi:
                fp += 1
    return tp, fp, n


def test_train_eval_export_round_trip(imported, tmp_path):
    import torch

    torch.set_num_threads(1)
    _, out = imported
    cfg = yaml.safe_load((ROOT / "config" / "train" / "ci.yaml").read_text())
    cfg.update(model=str(ROOT / "config" / "model_default.yaml"), train_data=str(out), val_data=None, steps=4,
               checkpoint_every=2, warmup_steps=1, detector_warmup_steps=1, ramp_steps=1, log_every=1)
    cfg["model_overrides"]["score_threshold"] = 0.0  # an untrained detector: keep its boxes, so changes exist
    (tmp_path / "socd.yaml").write_text(yaml.safe_dump(cfg))
    run = tmp_path / "run"
    assert main(["train", "--config", str(tmp_path / "socd.yaml"), "--out", str(run), "--no-progress"]) == 0
    assert main(["export-model", str(run), "--out", str(tmp_path / "m")]) == 0
    w = tmp_path / "m" / "default.safetensors"
    exp = tmp_path / "exp" / "changes.json"
    exp.parent.mkdir()
    assert main(["eval", "--data", str(out), "--weights", str(w), "--out", str(tmp_path / "eval"),
                 "--export-socd", str(exp), "--no-progress"]) == 0
    files = sorted(p.name for p in exp.parent.iterdir())
    assert files == ["changes.vp1.gt.json", "changes.vp1.json", "changes.vp2.gt.json", "changes.vp2.json"]
    cats = ["building", "pole", "car", "traffic_sign"]
    pooled = {c: [0, 0, 0] for c in cats}
    n_results = 0
    for vp, n_pairs in ((1, 3), (2, 1)):
        gt = json.loads((exp.parent / f"changes.vp{vp}.gt.json").read_text())
        res = load_res(gt, json.loads((exp.parent / f"changes.vp{vp}.json").read_text()))
        n_results += len(res)
        assert sorted(i["id"] for i in gt["images"]) == list(range(2 * n_pairs))
        assert gt["categories"] == [{"id": i + 1, "name": c} for i, c in enumerate(cats)]
        assert {r["category_id"] for r in res} <= {1, 2, 3, 4}
        for a in gt["annotations"]:
            assert a["area"] == pytest.approx(a["bbox"][2] * a["bbox"][3], abs=0.01) and a["iscrowd"] == 0
        for k, c in enumerate(cats):
            for i, v in enumerate(their_counts(gt, res, k + 1, 0.0, 1e10)):
                pooled[c][i] += v
    # ground truth of the export = the changed objects of the import (set 1: pole x2, building, sign; 102: sign)
    gt1 = json.loads((exp.parent / "changes.vp1.gt.json").read_text())
    assert sorted((a["image_id"], a["category_id"]) for a in gt1["annotations"]) == [(0, 1), (0, 2), (1, 2), (1, 4),
                                                                                       (3, 4)]
    assert n_results > 0  # the untrained detector at score 0 reports changes: the round trip has content
    # objcd eval's own COCO-style figures = the exported files scored by their rules
    with open(tmp_path / "eval" / "results.csv") as f:
        row = next(r for r in csv.DictReader(f) if r["set"] == "all")
    ps, rs = [], []
    for c, (tp, fp, n) in pooled.items():
        if n:
            ps.append(tp / (tp + fp) if tp + fp else 0.0)
            rs.append(tp / n)
    assert float(row["coco_p50"]) == pytest.approx(np.mean(ps), abs=1e-4)
    assert float(row["coco_r50"]) == pytest.approx(np.mean(rs), abs=1e-4)
    md = (tmp_path / "eval" / "results.md").read_text()
    assert "Changed objects, COCO style" in md and "| small |" in md


# ---------------------------------------------------------------- the metric on hand-made cases
def test_coco_change_metric_rules():
    from objcd_ros.train.coco_metrics import ChangeCocoMeter, eval_image

    big = (0.0, 1e10)
    gt = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    # a duplicate of a matched object is a false positive; IoU exactly 0.5 matches
    dets = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [20, 0, 30, 5]], float)
    assert eval_image(dets, [0.9, 0.8, 0.7], gt, big) == (2, 1, 2)
    # the higher score takes the object, whatever its IoU
    assert eval_image(np.array([[1, 0, 11, 10], [0, 0, 10, 10]], float), [0.9, 0.5], gt[:1], big) == (1, 1, 1)
    # area ranges: a large gt is ignored in "small", and so is the detection that matched it;
    # an unmatched detection outside the range is not a false positive there
    gt2 = np.array([[0, 0, 100, 100], [200, 0, 210, 10]], float)
    d2 = np.array([[0, 0, 100, 100], [300, 0, 400, 100], [200, 0, 210, 10]], float)
    assert eval_image(d2, [0.9, 0.8, 0.7], gt2, (0, 32.0 ** 2)) == (1, 0, 1)
    assert eval_image(d2, [0.9, 0.8, 0.7], gt2, (96.0 ** 2, 1e10)) == (1, 1, 1)
    # at most 100 detections per image and class
    many = np.tile([[0, 0, 10, 10]], (150, 1)).astype(float)
    assert eval_image(many, np.linspace(1, 0.01, 150), gt[:1], big) == (1, 99, 1)
    m = ChangeCocoMeter(["a", "b", "c"])
    m.update(dets, ["a", "a", "a"], [0.9, 0.8, 0.7], gt, ["a", "a"])
    m.update(np.array([[0, 0, 5, 5]], float), ["b"], [0.5], np.zeros((0, 4)), [])  # no gt of b: NaN, not 0
    m.update(np.zeros((0, 4)), [], [], np.array([[0, 0, 50, 50]], float), ["c"])
    t = m.table()
    assert t["all"]["a"] == pytest.approx((2 / 3, 1.0, 0.8))
    assert all(math.isnan(v) for v in t["all"]["b"]) and t["all"]["c"] == (0.0, 0.0, 0.0)
    assert t["all"]["mean"][:2] == pytest.approx((1 / 3, 0.5))
    assert t["medium"]["c"] == (0.0, 0.0, 0.0) and math.isnan(t["large"]["a"][0])
