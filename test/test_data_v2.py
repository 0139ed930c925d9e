"""Benchmark v2: catalogue look-alikes, unmatched reasons, ignore regions, format v2, validator gaps."""
import json
import shutil

import numpy as np
import pytest

from objcd_ros.cli import main
from objcd_ros.data import DatasetWriter, SynthConfig, generate_location, load_dataset, validate_dataset
from objcd_ros.data.catalogue import parse_reuse
from objcd_ros.data.generator import REASONS, _rng
from objcd_ros.data.matchers import ambiguity, match_gated_enn, match_gated_nn, no_reject_ceiling
from objcd_ros.data.scene import REPLACED, generate_scene

CFG = SynthConfig(width=256, height=128, min_area=20)
SEED = 3


def _scene(loc, cfg=CFG):
    return generate_scene(_rng(SEED, loc), cfg.x_range, cfg.shares, cfg.density, cfg.town, cfg.reuse, SEED,
                          cfg.clutter)


@pytest.fixture(scope="module")
def samples():
    return {loc: generate_location(SEED, loc, (1, 4), CFG) for loc in range(3)}


def _look(prims):
    return [(p.template, p.scale, [(m.tex, m.tint, m.fit, m.tile_m) for m in p.materials]) for p in prims]


def _local(slot, epoch):
    """A slot's primitives relative to its position (so two places can be compared)."""
    return [(p.template, tuple(np.round(p.scale, 9)), round(p.yaw - slot.yaw, 9),
             [(m.tex, m.tint) for m in p.materials]) for p in slot.prims[epoch]]


def test_catalogue_reuse_gives_identical_instances_in_one_view(samples):
    found = 0
    for loc, pairs in samples.items():
        scene = _scene(loc)
        s = pairs[0]
        for v in (0, 1):
            by_model = {}
            for k in getattr(s, f"ids{v}"):
                slot = scene.slot(int(k))
                by_model.setdefault((slot.categories[v], slot.models[v]), []).append(slot)
            for (cat, model), slots in by_model.items():
                if len(slots) > 1:
                    found += 1
                    a, b = slots[0], slots[1]
                    # same model, same shapes, sizes, textures and tints
                    assert [x[:2] + x[3:] for x in _local(a, v)] == [x[:2] + x[3:] for x in _local(b, v)]
    assert found >= 3


def test_no_reuse_makes_every_object_unique():
    scene = _scene(0, SynthConfig(width=256, height=128, reuse=0.0))
    # every object has its own design, except the regularly spaced street lights of a side
    seeds = [s.models[0].seed for s in scene.slots if s.models[0] is not None and s.categories[0] != "street_light"]
    assert len(seeds) == len(set(seeds))
    assert parse_reuse("low") < parse_reuse("paper") < parse_reuse("high") and parse_reuse("0.25") == 0.25
    with pytest.raises(ValueError):
        parse_reuse("lots")
    with pytest.raises(ValueError):
        parse_reuse(1.5)


def test_replaced_objects_are_another_model_or_category():
    scene = _scene(1)
    rep = [s for s in scene.slots if s.status == REPLACED]
    assert rep
    for s in rep:
        assert s.categories[0] != s.categories[1] or s.models[0] != s.models[1]


def test_unmatched_reasons_agree_with_instance_maps(samples):
    seen = set()
    for loc, pairs in samples.items():
        scene = _scene(loc)
        for s in pairs:
            um = s.unmatched()
            for v in (0, 1):
                reasons = getattr(s, f"reasons{v}")
                ids = getattr(s, f"ids{v}")
                other = getattr(s, f"instances{1 - v}")
                other_ids = set(getattr(s, f"ids{1 - v}").tolist())
                assert len(reasons) == len(ids)
                assert all(reasons[i] == "" for i in set(range(len(ids))) - set(um[v].tolist()))
                for i in um[v]:
                    r, k = reasons[i], int(ids[i])
                    seen.add(r)
                    assert r in REASONS
                    assert k not in other_ids
                    pix = int(np.count_nonzero(other == k))
                    if r in ("removed", "added"):
                        assert r == ("removed" if v == 0 else "added")
                        assert pix == 0 and scene.slot(k).categories[1 - v] is None
                        assert getattr(s, f"changed{v}")[i]
                    else:
                        assert scene.slot(k).categories[1 - v] is not None
                        ys, xs = np.nonzero(other == k)
                        small = pix < CFG.min_area or (np.ptp(xs) + 1 < CFG.min_side or np.ptp(ys) + 1 < CFG.min_side)
                        assert small, (r, pix)
                if s.set_id == 1:  # same pose: nothing leaves the field of view
                    assert "out_of_view" not in [reasons[i] for i in um[v]
                                                 if scene.slot(int(ids[i])).status == "unchanged"]
    assert {"removed", "added", "occluded"} <= seen


def test_ignore_regions_are_the_unannotated_visible_objects(samples):
    for pairs in samples.values():
        for s in pairs:
            for v in (0, 1):
                inst = getattr(s, f"instances{v}")
                ann, ign = set(getattr(s, f"ids{v}").tolist()), getattr(s, f"ignore_ids{v}")
                assert not ann & set(ign.tolist())
                assert ann | set(ign.tolist()) == set(np.unique(inst).tolist()) - {0}
                for box, k in zip(getattr(s, f"ignore{v}"), ign):
                    ys, xs = np.nonzero(inst == k)
                    np.testing.assert_array_equal(box, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
                    assert len(xs) < CFG.min_area or min(np.ptp(xs), np.ptp(ys)) + 1 < CFG.min_side


@pytest.fixture(scope="module")
def v2_dir(tmp_path_factory, samples):
    root = tmp_path_factory.mktemp("v2")
    with DatasetWriter(root) as w:
        for pairs in samples.values():
            for s in pairs:
                w.write(s)
    return root


def test_format_v2_round_trip_and_version1_still_reads(v2_dir, samples, tmp_path):
    assert json.loads((v2_dir / "dataset.json").read_text())["version"] == 2
    assert validate_dataset(v2_dir) == []
    ds = load_dataset(v2_dir)
    flat = [s for pairs in samples.values() for s in pairs]
    for a, b in zip(ds, flat):
        for v in (0, 1):
            assert getattr(a, f"reasons{v}") == getattr(b, f"reasons{v}")
            np.testing.assert_array_equal(getattr(a, f"ignore{v}"), getattr(b, f"ignore{v}"))
            np.testing.assert_array_equal(getattr(a, f"ignore_ids{v}"), getattr(b, f"ignore_ids{v}"))
    # a version-1 dataset (no reasons, no ignore regions) still loads and validates
    old = tmp_path / "v1"
    shutil.copytree(v2_dir, old)
    meta = json.loads((old / "dataset.json").read_text())
    meta["version"] = 1
    (old / "dataset.json").write_text(json.dumps(meta))
    lines = []
    for line in (old / "pairs.jsonl").read_text().splitlines():
        rec = json.loads(line)
        for view in rec["views"]:
            view.pop("ignore")
            for o in view["objects"]:
                o.pop("reason", None)
        lines.append(json.dumps(rec))
    (old / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    assert validate_dataset(old) == []
    s = load_dataset(old)[0]
    assert s.reasons0 is None and s.ignore0 is None
    np.testing.assert_array_equal(s.boxes0, flat[0].boxes0)


@pytest.fixture
def broken(tmp_path, v2_dir):
    root = tmp_path / "broken"
    shutil.copytree(v2_dir, root)

    def edit(line_no, fn):
        index = root / "pairs.jsonl"
        lines = index.read_text().splitlines()
        rec = json.loads(lines[line_no - 1])
        fn(rec)
        lines[line_no - 1] = json.dumps(rec)
        index.write_text("\n".join(lines) + "\n")

    return root, edit


@pytest.mark.parametrize("bad", [["car"], {"name": "car"}])
def test_validator_category_list_or_dict(broken, bad):
    root, edit = broken
    edit(1, lambda rec: rec["views"][0]["objects"][0].update(category=bad))
    msgs = [str(p) for p in validate_dataset(root)]
    assert f"pairs.jsonl:1: views[0].objects[0].category: must be a category name (string), got {bad!r}" in msgs


def test_validator_rejects_booleans_as_numbers_without_pixel_checks(broken, capsys):
    root, edit = broken

    def corrupt(rec):
        rec["views"][1]["objects"][0]["box"] = [True, 2, 30, 40]
        rec["views"][1]["objects"][1]["id"] = False
        rec["matches"][0] = [True, rec["matches"][0][1]]

    edit(2, corrupt)
    msgs = [str(p) for p in validate_dataset(root, check_pixels=False)]
    assert "pairs.jsonl:2: views[1].objects[0].box: must be [x1, y1, x2, y2] numbers, got [True, 2, 30, 40]" in msgs
    assert "pairs.jsonl:2: views[1].objects[1].id: must be an integer, got False" in msgs
    assert any(m.startswith("pairs.jsonl:2: matches[0]: must be [i, j] integers") for m in msgs)
    assert main(["validate", "--no-pixels", str(root)]) == 1
    assert "views[1].objects[0].box: must be" in capsys.readouterr().out


def test_validator_checks_reasons_and_ignore_regions(broken):
    root, edit = broken
    recs = [json.loads(x) for x in (root / "pairs.jsonl").read_text().splitlines()]
    um = next(i for i, o in enumerate(recs[0]["views"][0]["objects"]) if "reason" in o)
    matched = recs[0]["matches"][0][0]

    def corrupt(rec):
        objs = rec["views"][0]["objects"]
        objs[um]["reason"] = "vanished"
        objs[matched]["reason"] = "occluded"
        rec["views"][1]["ignore"][0]["box"] = [1, 2, 3]
        rec["views"][1]["ignore"].append({"box": [0, 0, 4, 4], "id": rec["views"][1]["objects"][0]["id"]})

    edit(1, corrupt)
    text = "\n".join(str(p) for p in validate_dataset(root))
    assert f"pairs.jsonl:1: views[0].objects[{um}].reason: must be one of out_of_view" in text
    assert f"pairs.jsonl:1: views[0].objects[{matched}].reason: 'occluded' on a matched object" in text
    assert "pairs.jsonl:1: views[1].ignore[0].box: must be [x1, y1, x2, y2] numbers" in text
    assert "is also an annotated object" in text


def test_synth_report_on_malformed_data_names_file_line_field(broken, capsys):
    root, edit = broken

    def corrupt(rec):
        rec["views"][0]["objects"][0]["box"] = [1, 2, 3]
        rec["views"][1]["objects"][0]["category"] = ["car"]

    edit(3, corrupt)
    assert main(["synth-report", str(root)]) == 1
    out, err = capsys.readouterr()
    assert "pairs.jsonl:3: views[0].objects[0].box: must be [x1, y1, x2, y2] numbers, got [1, 2, 3]" in err
    assert "pairs.jsonl:3: views[1].objects[0].category:" in err
    assert "Traceback" not in out + err


def test_difficulty_matchers():
    # two identical-looking cars (label 6) swap places between views: NN picks by appearance,
    # the epipolar weight (F of a pure x translation: horizontal lines) fixes it
    boxes0 = np.array([[10, 10, 30, 30], [10, 60, 30, 80]], np.float32)
    boxes1 = np.array([[40, 10, 60, 30], [40, 60, 60, 80]], np.float32)
    labels = np.array([6, 6])
    app = np.array([[0.5, 0.4], [0.4, 0.5]])  # appearance prefers the wrong partners
    F = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # x1^T F x0 = 0 <=> y1 = y0
    gt = np.array([[0, 0], [1, 1]])
    assert {tuple(p) for p in match_gated_nn(app, labels, labels).tolist()} == {(0, 1), (1, 0)}
    assert {tuple(p) for p in match_gated_enn(app, F, boxes0, boxes1, labels, labels).tolist()} == {(0, 0), (1, 1)}
    assert ambiguity(app, labels, labels, gt) == (4, 4)
    # gating: a bench (7) never pairs with a car
    assert len(match_gated_nn(np.zeros((1, 1)), [7], [6])) == 0
    # ceiling: cars 0,1 vs car 0 + bench; one true car match, one car removed -> (car1, phi) correct,
    # the bench is (phi, 1) correct: 3 / 3
    assert no_reject_ceiling([6, 6], [6, 7], [[0, 0]]) == (3, 3)
    # two unmatched cars must be paired by a no-reject matcher: 0 of 1 pair correct
    assert no_reject_ceiling([6], [6], []) == (0, 1)


def test_appearance_cost_ignores_brightness_and_tells_patterns_apart():
    from objcd_ros.data.matchers import appearance_cost

    rng = np.random.default_rng(0)
    img0 = rng.integers(0, 255, (64, 128, 3)).astype(np.uint8)
    img1 = np.clip(img0.astype(np.float32) * 0.7 + 20, 0, 255).astype(np.uint8)  # darker epoch
    boxes = np.array([[0, 0, 32, 32], [64, 16, 96, 48]], np.float32)
    c = appearance_cost(img0, boxes, img1, boxes)
    assert c.shape == (2, 2) and c[0, 0] < 0.02 and c[1, 1] < 0.02 and min(c[0, 1], c[1, 0]) > 0.3
    assert appearance_cost(img0, boxes[:0], img1, boxes).shape == (0, 2)


def test_report_difficulty_columns(samples, tmp_path):
    from objcd_ros.data.report import compute_report

    root = tmp_path / "r"
    with DatasetWriter(root) as w:
        for pairs in samples.values():
            for s in pairs:
                w.write(s)
    stats = compute_report(load_dataset(root))
    s1, s4 = stats["#1"], stats["#4"]
    assert s1.nn.correct == s1.enn.correct and s1.nn.total == s1.enn.total  # F = 0 at set #1: ENN is NN
    for st in (s1, s4):
        assert max(st.nn.value, st.enn.value) <= st.ceiling.value + 1e-9
        assert 0 <= st.ambiguity <= 1
        assert sum(st.reasons.values()) == st.unmatched and set(st.reasons) <= set(REASONS)
        assert st.ignore and min(st.ignore) >= 0
