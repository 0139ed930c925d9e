"""CI smoke test of training and evaluation: `objcd train` (CI config, ~20 s), exact
--resume, `objcd export-model`, `objcd eval` on 8 pairs, and the shipped-model loader."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from objcd_ros.cli import main

ROOT = Path(__file__).resolve().parents[1]
CI = ROOT / "config" / "train" / "ci.yaml"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("run")
    assert main(["train", "--config", str(CI), "--out", str(out), "--no-progress"]) == 0
    return out


def _log(run):
    with open(run / "log.csv") as f:
        return [r for r in csv.DictReader(f) if r["lr_scale"] != "val"]


def test_training_loss_falls_and_gate_learns(run):
    rows = _log(run)
    assert int(rows[-1]["step"]) == 60
    first = np.mean([float(r["loss"]) for r in rows[:2]])
    last = np.mean([float(r["loss"]) for r in rows[-3:]])
    assert last < 0.6 * first, (first, last)
    gate = [float(r["loss_gate"]) for r in rows]
    assert np.mean(gate[-3:]) < np.mean(gate[:2])
    assert all(np.isfinite(float(r["grad_norm"])) for r in rows)
    assert [float(r["backbone_grad"]) for r in rows[:2]] == [0.0, 0.0]  # detector warm-up
    s = json.loads((run / "summary.json").read_text())
    cal = s["gate_calibration"]
    assert cal["gate_loss_after"] <= cal["gate_loss_before"] and cal["positives"] > 0
    assert (run / "data" / "train" / "pairs.jsonl").is_file()  # rendered to disk once
    assert (run / "latest").read_text().strip() == "checkpoint-0000060.safetensors"


def test_existing_run_needs_resume(run, capsys):
    assert main(["train", "--config", str(CI), "--out", str(run), "--no-progress"]) == 1
    assert "--resume" in capsys.readouterr().err


def test_export_and_eval_write_sane_reports(run, tmp_path, capsys):
    models = tmp_path / "models"
    assert main(["export-model", str(run), "--out", str(models)]) == 0
    w = models / "default.safetensors"
    assert w.is_file() and (models / "default.yaml").is_file() and w.stat().st_size < 20e6
    from objcd_ros.model import load_default

    model = load_default(models)
    assert model.cfg.classes == json.loads((run / "data" / "train" / "dataset.json").read_text())["categories"]
    rep = tmp_path / "eval"
    assert main(["eval", "--data", str(run / "data" / "val"), "--weights", str(w), "--methods", "egmnet_dt,nn",
                 "--limit", "8", "--out", str(rep), "--no-progress"]) == 0
    for name in ("results.md", "results.csv", "results.png"):
        assert (rep / name).is_file() and (rep / name).stat().st_size > 100
    with open(rep / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"egmnet_dt", "nn"} and {r["set"] for r in rows} == {"1", "2", "3", "4", "all"}
    for r in rows:
        for k in ("acc_gt", "acc_det", "ap50", "miou_det", "miou_gt"):
            assert 0.0 <= float(r[k]) <= 1.0, (k, r[k])
        assert float(r["latency_ms"]) > 0
    allrow = next(r for r in rows if r["method"] == "egmnet_dt" and r["set"] == "all")
    assert int(allrow["pairs"]) == 8
    assert float(allrow["acc_gt"]) > 0.3
    assert float(allrow["gate_p_true"]) > float(allrow["gate_p_wrong"]) + 0.2  # the gate learned something
    assert "| egmnet_dt | 1 |" in (rep / "results.md").read_text()
    import cv2

    assert cv2.imread(str(rep / "results.png")).shape[:2] == (400, 640)


def test_resume_continues_exactly(run, tmp_path, capsys):
    import dataclasses

    from objcd_ros.train.checkpoint import read_checkpoint
    from objcd_ros.train.config import TrainConfig
    from objcd_ros.train.loop import train

    cfg = TrainConfig.from_file(CI)
    cfg.train_data, cfg.val_data = str(run / "data" / "train"), None
    cfg.steps, cfg.checkpoint_every, cfg.lr_schedule, cfg.lr_min_factor = 6, 3, "cosine", 0.1
    a = train(cfg, tmp_path / "a", progress=False)
    train(cfg, tmp_path / "b", progress=False, max_steps=4)  # "interrupted" after step 4
    capsys.readouterr()
    b = train(cfg, tmp_path / "b", resume=True, progress=False)
    assert "warning" not in capsys.readouterr().err
    ta, _ = read_checkpoint(a["checkpoint"])
    tb, _ = read_checkpoint(b["checkpoint"])
    assert ta.keys() == tb.keys() and any(k.startswith("optim.") for k in ta)
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    # resuming with another schedule works but says that the LR curve changed
    train(cfg, tmp_path / "c", progress=False, max_steps=3)
    train(dataclasses.replace(cfg, steps=8), tmp_path / "c", resume=True, progress=False, max_steps=1)
    err = capsys.readouterr().err
    assert "another schedule" in err and "steps 6 -> 8" in err


def test_load_default_fails_clearly_without_shipped_files(tmp_path):
    from objcd_ros.model import load_default

    with pytest.raises(FileNotFoundError, match="no shipped default model"):
        load_default(tmp_path)


def test_shipped_model_is_package_data():
    from setuptools import distutils  # noqa: F401  (setuptools' bundled distutils)
    from distutils.core import run_setup
    import os

    cwd = os.getcwd()
    try:
        os.chdir(ROOT)
        dist = run_setup(str(ROOT / "setup.py"), stop_after="init")
    finally:
        os.chdir(cwd)
    assert "models/*.safetensors" in dist.package_data["objcd_ros"]
    assert "models/*.yaml" in dist.package_data["objcd_ros"]
    from objcd_ros.model import default_weights_path

    p = default_weights_path()
    assert p.parent == ROOT / "objcd_ros" / "models" or p.parent.name == "models"
    # what the shipped model must reach (and its size) is checked in test/test_model_card.py


def test_eval_overrides_and_bad_input(run, tmp_path, capsys):
    models = tmp_path / "m"
    assert main(["export-model", str(run / "latest").replace("/latest", ""), "--out", str(models)]) == 0
    w = str(models / "default.safetensors")
    assert main(["eval", "--data", str(run / "data" / "val"), "--weights", w, "--limit", "4", "--sets", "2,4",
                 "--override", "epipolar_norm=box_i", "--gt-only", "--out", str(tmp_path / "e"), "--no-progress"]) == 0
    with open(tmp_path / "e" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["set"] for r in rows} == {"2", "4", "all"}
    assert all(0 <= float(r["acc_gt"]) <= 1 and r["acc_det"] == "-" for r in rows)
    capsys.readouterr()
    assert main(["eval", "--data", str(run / "data" / "val"), "--weights", w, "--override", "bogus=1",
                 "--out", str(tmp_path / "e2"), "--no-progress"]) == 1
    assert "bogus" in capsys.readouterr().err
    assert main(["eval", "--data", str(run / "data" / "val"), "--weights", w, "--methods", "xyz"]) == 1
    assert main(["export-model", str(tmp_path / "nothing"), "--out", str(models)]) == 1


def test_init_starts_a_new_run_from_exported_weights(run, tmp_path, capsys):
    """--init: a later session continues training from the shipped weights when the run
    folder (checkpoints with optimizer state) is gone."""
    from objcd_ros.model import ModelConfig, OBJCDNet, load_default
    from objcd_ros.train.loop import _init_from

    models = tmp_path / "models"
    assert main(["export-model", str(run), "--out", str(models)]) == 0
    src = load_default(models)
    torch.manual_seed(123)
    fresh = OBJCDNet(ModelConfig.from_file(run / "model.yaml"), load_pretrained=False)
    key = next(k for k, v in src.state_dict().items() if v.is_floating_point() and v.numel() > 10)
    assert not torch.equal(fresh.state_dict()[key], src.state_dict()[key])
    _init_from(fresh, str(models / "default.safetensors"))
    for k, v in src.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k
    other = ModelConfig.from_file(run / "model.yaml").to_dict()
    other["change_hidden"] = int(other["change_hidden"]) * 2
    with pytest.raises(ValueError, match="architecture differs"):
        _init_from(OBJCDNet(ModelConfig.from_dict(other), load_pretrained=False), str(models / "default.safetensors"))
    assert main(["train", "--config", str(CI), "--out", str(tmp_path / "r2"), "--init", str(tmp_path / "nope.safetensors"),
                 "--no-progress"]) == 1
    assert "no such weights file" in capsys.readouterr().err


def test_lr_schedule_warmup_then_cosine_to_floor():
    from objcd_ros.train.config import TrainConfig
    from objcd_ros.train.loop import lr_factor

    const = TrainConfig(steps=100, warmup_steps=10)
    assert lr_factor(const, 0) == pytest.approx(0.1)
    assert lr_factor(const, 9) == pytest.approx(1.0)
    assert lr_factor(const, 99) == 1.0
    cos = TrainConfig(steps=100, warmup_steps=10, lr_schedule="cosine", lr_min_factor=0.05)
    assert lr_factor(cos, 4) == pytest.approx(0.5)  # warm-up is the same
    assert lr_factor(cos, 10) == pytest.approx(1.0)
    assert lr_factor(cos, 99) == pytest.approx(0.05)
    assert lr_factor(cos, 500) == pytest.approx(0.05)  # past the end: stays at the floor
    mid = lr_factor(cos, 10 + 89 // 2)
    assert 0.05 < mid < 1.0 and mid == pytest.approx(0.525, abs=0.01)
    falling = [lr_factor(cos, s) for s in range(10, 100)]
    assert all(a >= b for a, b in zip(falling, falling[1:]))
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ValueError, match="lr_min_factor"):
        TrainConfig(lr_schedule="cosine", lr_min_factor=1.5)


def test_frozen_detector_trains_only_the_heads(run, tmp_path):
    """train_detector: false (per-method heads on a shared detector): the detector's weights
    stay exactly as initialised, the matcher's move, and the loss is the heads' losses only."""
    import yaml

    from objcd_ros.model import load_default
    from objcd_ros.train.config import TrainConfig
    from objcd_ros.train.loop import train

    models = tmp_path / "models"
    assert main(["export-model", str(run), "--out", str(models)]) == 0
    data = yaml.safe_load(CI.read_text())
    data.update(train_detector=False, steps=6, detector_warmup_steps=0, ramp_steps=0, warmup_steps=0,
                train_data=str(run / "data" / "train"), val_data=None, checkpoint_every=6,
                model=str(run / "model.yaml"), model_overrides={"method": "gmn"})
    cfg = TrainConfig.from_dict(data)
    out = tmp_path / "heads"
    train(cfg, out, progress=False, init=str(models / "default.safetensors"))
    src = load_default(models).state_dict()
    from safetensors.torch import load_file

    ckpt = sorted(out.glob("checkpoint-*.safetensors"))[-1]
    got = {k[len("model."):]: v for k, v in load_file(str(ckpt)).items() if k.startswith("model.")}
    det = [k for k in src if k.startswith("detector.") and src[k].is_floating_point()]
    assert det and all(torch.equal(got[k], src[k]) for k in det)
    heads = [k for k in src if k.startswith("matcher.") and src[k].is_floating_point()]
    assert any(not torch.equal(got[k], src[k]) for k in heads)
    att = [k for k in src if k.startswith("attention.") and src[k].is_floating_point()]
    assert att and any(not torch.equal(got[k], src[k]) for k in att)  # object attention still learns
    with open(out / "log.csv") as f:
        row = next(csv.DictReader(f))
    total = sum(float(row[k]) for k in ("loss_gm", "loss_gate", "loss_cd"))
    assert float(row["loss"]) == pytest.approx(total, rel=1e-4)


def test_detector_heads_fine_tune_multi_scale_on_two_datasets(run, tmp_path):
    """trainable prefixes + train_min_sizes + a list of training datasets (stage4_det.yaml):
    only the RPN / box head move (the backbone, FPN, attention, matcher and change head stay
    exactly as initialised), both datasets are read, the images are seen at several sizes,
    and the exported config keeps the model's own min_size."""
    import yaml

    from objcd_ros.model import load_default
    from objcd_ros.train import loop
    from objcd_ros.train.config import TrainConfig

    models = tmp_path / "models"
    assert main(["export-model", str(run), "--out", str(models)]) == 0
    data = yaml.safe_load(CI.read_text())
    data.update(steps=6, warmup_steps=0, checkpoint_every=6, val_data=None, calibrate_gate=False,
                model=str(run / "model.yaml"), model_overrides={},
                train_data=[str(run / "data" / "train"), str(run / "data" / "val")],
                train_min_sizes=[96, 160], train_max_size=320,
                trainable=["detector.rcnn.rpn.", "detector.rcnn.roi_heads."])
    cfg = TrainConfig.from_dict(data)
    sizes, seen = set(), []
    real_step = loop._train_step

    def spy(cfg_, s, batch, step, t0):
        seen.extend(b["live_image"].shape[-2:] for b in batch)
        t = s.model.detector.rcnn.transform
        orig = t.resize

        def resize(image, target=None):
            out = orig(image, target)
            sizes.add(min(out[0].shape[-2:]))
            return out

        t.resize = resize
        try:
            return real_step(cfg_, s, batch, step, t0)
        finally:
            del t.resize

    loop._train_step = spy
    try:
        loop.train(cfg, tmp_path / "heads", progress=False, init=str(models / "default.safetensors"))
    finally:
        loop._train_step = real_step
    assert sizes == {96, 160}, sizes  # multi-scale: both short sides drawn (24 images, p(miss) ~ 2^-23)
    src = load_default(models).state_dict()
    from safetensors.torch import load_file

    ckpt = sorted((tmp_path / "heads").glob("checkpoint-*.safetensors"))[-1]
    got = {k[len("model."):]: v for k, v in load_file(str(ckpt)).items() if k.startswith("model.")}
    moving = [k for k in src if k.startswith(("detector.rcnn.rpn.", "detector.rcnn.roi_heads."))]
    fixed = [k for k in src if k not in moving and src[k].is_floating_point()]
    assert moving and any(not torch.equal(got[k], src[k]) for k in moving)
    assert fixed and all(torch.equal(got[k], src[k]) for k in fixed)
    assert yaml.safe_load((tmp_path / "heads" / "model.yaml").read_text())["min_size"] == 128
    bad = dict(data, trainable=["detector.nothing."])
    with pytest.raises(ValueError, match="no parameter name starts with"):
        loop.train(TrainConfig.from_dict(bad), tmp_path / "bad", progress=False)
    with pytest.raises(ValueError, match="train_min_sizes"):
        TrainConfig.from_dict(dict(data, train_min_sizes=[8]))


def test_export_sets_inference_settings_only(run, tmp_path, capsys):
    import yaml

    from objcd_ros.model import load_default

    models = tmp_path / "m"
    assert main(["export-model", str(run), "--out", str(models), "--set", "score_threshold=0.6",
                 "--set", "class_agnostic_nms=0.3", "--set", "change_threshold=0.4"]) == 0
    cfg = yaml.safe_load((models / "default.yaml").read_text())
    cfg = cfg.get("config", cfg)
    assert (cfg["score_threshold"], cfg["class_agnostic_nms"], cfg["change_threshold"]) == (0.6, 0.3, 0.4)
    m = load_default(models)
    assert m.cfg.score_threshold == 0.6 and m.detector.rcnn.roi_heads.score_thresh == 0.6
    plain = tmp_path / "plain"
    assert main(["export-model", str(run), "--out", str(plain)]) == 0
    a, b = load_default(plain).state_dict(), m.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # same weights
    capsys.readouterr()
    assert main(["export-model", str(run), "--out", str(tmp_path / "x"), "--set", "change_hidden=8"]) == 1
    assert "cannot be set at export" in capsys.readouterr().err
    assert main(["export-model", str(run), "--out", str(tmp_path / "x"), "--set", "class_agnostic_nms=2"]) == 1
    assert "class_agnostic_nms" in capsys.readouterr().err
    for bad in ("class_agnostic_nms=null", "gamma=5", "detections_per_image=0", "gamma=abc"):
        assert main(["export-model", str(run), "--out", str(tmp_path / "x"), "--set", bad]) == 1, bad
        assert bad.split("=")[0] in capsys.readouterr().err
    assert main(["export-model", str(run), "--out", str(tmp_path / "y"), "--set", "change_threshold=1e-3"]) == 0
    assert yaml.safe_load((tmp_path / "y" / "default.yaml").read_text())["change_threshold"] == 0.001


def test_export_re_exports_a_model_file_with_new_settings(run, tmp_path):
    from objcd_ros.model import load_default

    src = tmp_path / "src"
    assert main(["export-model", str(run), "--out", str(src)]) == 0
    dst = tmp_path / "dst"
    assert main(["export-model", str(src / "default.safetensors"), "--out", str(dst), "--set", "gamma=0.7"]) == 0
    a, b = load_default(src), load_default(dst)
    assert b.cfg.gamma == 0.7 and a.cfg.gamma != 0.7
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())


def _csv_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_tune_picks_from_the_grid_and_scores_like_eval(run, tmp_path, capsys):
    """objcd tune on the CI val split with a tiny grid: report written, chosen setting in the grid,
    folds adding up to the pooled counts, and the change P/R/F1 of a setting equal to a direct
    `objcd eval --override` of it on the same pairs (the tuner scores with the eval's code)."""
    import itertools

    from objcd_ros.model import load_default

    models = tmp_path / "m"
    assert main(["export-model", str(run), "--out", str(models)]) == 0
    w = models / "default.safetensors"
    val = run / "data" / "val"
    rep = tmp_path / "tune"
    grid = {"score_threshold": [0.05, 0.3], "class_agnostic_nms": [0.0, 0.5], "gamma": [0.5, 0.9],
            "change_threshold": [0.05, 0.5]}
    capsys.readouterr()
    assert main(["tune", "--data", str(val), "--weights", str(w), "--limit", "8", "--folds", "2",
                 "--score", "0.05,0.3", "--nms", "0,0.5", "--gamma", "0.9,0.5", "--change-threshold", "0.05,0.5",
                 "--out", str(rep), "--no-progress"]) == 0
    out = capsys.readouterr().out
    for name in ("results.md", "results.csv", "results.json"):
        assert (rep / name).is_file() and (rep / name).stat().st_size > 100
    res = json.loads((rep / "results.json").read_text())
    assert res["pairs"] == 8 and sum(res["fold_sizes"]) == 8 and len(res["fold_sizes"]) == 2
    assert res["grid"] == grid
    keys = ("score_threshold", "class_agnostic_nms", "gamma", "change_threshold")
    candidates = set(itertools.product(*grid.values()))
    chosen = tuple(res["chosen"][k] for k in keys)
    assert chosen in candidates and res["chosen"]["rank"] == 1
    assert len([r for r in res["rows"] if r["in_grid"]]) == len(candidates)
    cfg = load_default(models).cfg
    assert tuple(res["current"][k] for k in keys) == (cfg.score_threshold, cfg.class_agnostic_nms, cfg.gamma,
                                                     cfg.change_threshold)
    best = max(r["fold_f1_mean"] for r in res["rows"] if r["in_grid"] and r["fold_f1_mean"] is not None)
    assert res["chosen"]["fold_f1_mean"] == best
    for r in res["rows"]:
        for c in ("tp", "fp", "fn"):
            assert sum(f[c] for f in r["folds"]) == r["pooled"][c]
    rule = "best mean F1 over the 2 folds"
    assert rule in out and rule in (rep / "results.md").read_text()
    assert res["export_command"] in out and "--set change_threshold=" in res["export_command"]
    # the same setting through objcd eval: equal change figures (the chosen one, and one that re-thresholds)
    rows = _csv_rows(rep / "results.csv")
    other = next(r for r in rows if (r["score_threshold"], r["class_agnostic_nms"], r["match_threshold"],
                                     r["change_threshold"]) == ("0.05", "0.5", "0.9", "0.5"))
    for row in (next(r for r in rows if r["chosen"] == "1"), other):
        ev = tmp_path / f"eval{row['rank']}"
        assert main(["eval", "--data", str(val), "--weights", str(w), "--limit", "8", "--out", str(ev), "--no-progress",
                     "--override", f"score_threshold={row['score_threshold']}",
                     "--override", f"class_agnostic_nms={row['class_agnostic_nms']}",
                     "--override", f"gamma={row['match_threshold']}",
                     "--override", f"change_threshold={row['change_threshold']}"]) == 0
        e = next(r for r in _csv_rows(ev / "results.csv") if r["set"] == "all")
        assert int(e["pairs"]) == res["pairs"]
        assert (e["change_p"], e["change_r"], e["change_f1"]) == (row["change_p"], row["change_r"], row["change_f1"])
        assert (e["oov_flagged"], e["oov_seen"]) == (row["oov_flagged"], row["oov_seen"])
        assert int(row["tp"]) + int(row["fp"]) > 0  # something was flagged: the equality is not of empty figures
    # the printed line ships it
    shipped = tmp_path / "ship"
    shipped.mkdir()
    for name in ("default.safetensors", "default.yaml"):
        (shipped / name).write_bytes((models / name).read_bytes())
    line = res["export_command"].replace(str(w), str(shipped / "default.safetensors")).split()
    assert line[0] == "objcd" and main(line[1:]) == 0
    got = load_default(shipped).cfg
    assert tuple(getattr(got, k) for k in keys) == chosen


def test_tune_bad_input_is_one_clear_line(run, tmp_path, capsys):
    models = tmp_path / "m"
    assert main(["export-model", str(run), "--out", str(models)]) == 0
    w = str(models / "default.safetensors")
    val = str(run / "data" / "val")
    capsys.readouterr()
    for argv, needle in (
            (["--data", str(tmp_path / "nope"), "--weights", w], "data folder not found"),
            (["--data", val, "--weights", str(tmp_path / "none.safetensors")], "weights file not found"),
            (["--data", val, "--weights", w, "--score", "0.3,abc"], "--score: 'abc' is not a number"),
            (["--data", val, "--weights", w, "--nms", "1.5"], "--nms: 1.5 is outside [0, 1]"),
            (["--data", val, "--weights", w, "--gamma", ","], "--gamma: give at least one value"),
            (["--data", val, "--weights", w, "--change-threshold", "-1"], "--change-threshold: -1 is outside"),
            (["--data", val, "--weights", w, "--folds", "1"], "--folds must be at least 2"),
            (["--data", val, "--weights", w, "--limit", "8", "--folds", "5"], "cannot be split into 5 folds")):
        assert main(["tune", *argv, "--out", str(tmp_path / "t"), "--no-progress"]) == 1, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("objcd tune: error: ") and needle in err[0], (argv, err)
