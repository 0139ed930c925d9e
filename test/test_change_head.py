"""Issue 16: the projection change head, its cached-feature training (`objcd train-change`),
its calibrated probability, and the change-network figures of `objcd eval`."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def test_roc_auc_and_recall_at_precision_on_known_cases():
    from objcd_ros.train.metrics import recall_at_precision, roc_auc

    assert roc_auc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert roc_auc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
    assert roc_auc([0.5, 0.5], [0, 1]) == 0.5  # ties count half
    assert np.isnan(roc_auc([0.1, 0.2], [1, 1]))
    # ranked: 1 1 0 1 0 -> precision 1 at recall 2/3, 0.75 at recall 1
    r, t = recall_at_precision([0.9, 0.8, 0.7, 0.6, 0.5], [1, 1, 0, 1, 0], 0.8)
    assert r == pytest.approx(2 / 3) and t == pytest.approx(0.8)
    assert recall_at_precision([0.9, 0.8, 0.7, 0.6, 0.5], [1, 1, 0, 1, 0], 0.7)[0] == 1.0
    # a threshold never splits tied scores: 0.5 is shared by a changed and an unchanged pair
    assert recall_at_precision([0.9, 0.5, 0.5], [1, 1, 0], 0.9) == (0.5, 0.9)


def test_projection_head_outputs_and_config_rules():
    from objcd_ros.model import ModelConfig
    from objcd_ros.model.change_net import ProjectionChangeNet, roi_pixels

    torch.manual_seed(0)
    head = ProjectionChangeNet(8, hidden=4, dim=16, pixels=True)
    O1, O2 = torch.randn(5, 8, 7, 7), torch.randn(5, 8, 7, 7)
    img = torch.rand(3, 40, 60)
    P = roi_pixels(img, torch.tensor([[0, 0, 10, 10], [5, 5, 30, 20], [0, 0, 60, 40], [1, 2, 3, 4], [10, 10, 50, 30.]]))
    out = head(O1, O2, P, P)
    assert out.distance.shape == (5,) and ((out.distance >= 0) & (out.distance <= 4 + 1e-5)).all()
    assert torch.allclose(out.probability, torch.sigmoid(head.w_d * out.distance + head.b_d))
    assert torch.allclose(out.beta1.sum((1, 2)), torch.ones(5))
    same = head(O1, O1, P, P)  # identical inputs: distance 0, the lowest probability the head gives
    assert same.distance.abs().max() < 1e-5 and (same.probability <= out.probability + 1e-6).all()
    with pytest.raises(ValueError, match="pixels"):
        head(O1, O2)
    assert head(O1[:0], O2[:0], P[:0], P[:0]).probability.shape == (0,)
    with pytest.raises(ValueError, match="change_head: projection"):
        ModelConfig(change_score="probability")
    with pytest.raises(ValueError, match="probability"):
        ModelConfig(change_head="projection", change_score="probability", change_threshold=1.5)
    with pytest.raises(ValueError, match="change_head"):
        ModelConfig(change_head="mlp")


def test_difference_head_is_symmetric_calibrated_and_trainable():
    """``change_features: difference``: an MLP on the embeddings' squared difference and product;
    p = sigmoid(w_d raw + b_d), dropout only in training, and the loss reaches the MLP."""
    from objcd_ros.model import ModelConfig
    from objcd_ros.model.change_net import ProjectionChangeNet, build_change_net
    from objcd_ros.model.losses import change_loss

    torch.manual_seed(1)
    head = ProjectionChangeNet(8, hidden=4, dim=16, pixels=True, features="difference", dropout=0.5).eval()
    O1, O2 = torch.randn(6, 8, 7, 7), torch.randn(6, 8, 7, 7)
    P1, P2 = torch.rand(6, 3, 32, 32), torch.rand(6, 3, 32, 32)
    a, b = head(O1, O2, P1, P2), head(O1, O2, P1, P2)
    assert torch.equal(a.probability, b.probability) and a.raw.shape == (6,)  # eval: no dropout
    assert torch.allclose(a.probability, torch.sigmoid(head.logit(a.raw)))
    head.train()
    change_loss(head, head(O1, O2, P1, P2), torch.tensor([1.0, 1, 1, 0, 0, 0]), 1.0).backward()
    assert head.diff_net[0].weight.grad.abs().sum() > 0
    cfg = ModelConfig(change_head="projection", change_dim=16, change_hidden=4, change_pixels=True,
                      change_features="difference", change_pixel_size=32, change_score="probability")
    assert build_change_net(8, cfg).diff_net is not None
    with pytest.raises(ValueError, match="change_features"):
        ModelConfig(change_features="ratio")
    with pytest.raises(ValueError, match="change_pixel_size"):
        ModelConfig(change_pixel_size=0)


def test_balanced_draw_takes_its_share_of_hard_negatives():
    from objcd_ros.train.change_cache import balanced_draw

    g = torch.Generator().manual_seed(0)
    pos, neg, hard = torch.arange(0, 10), torch.arange(10, 100), torch.tensor([97, 98, 99])
    b = balanced_draw(pos, neg, hard, 20, 0.4, g)
    assert len(b) == 20 and bool((b[:10] < 10).all()) and bool((b[10:] >= 10).all())
    assert set(b[-4:].tolist()) <= {97, 98, 99}  # 40 % of the 10 unchanged: from the hard pool
    assert len(balanced_draw(pos, neg, None, 20, 0.4, g)) == 20  # no pool yet: all uniform


def test_change_loss_weighs_the_rare_changed_pairs_like_the_common_ones():
    """With 1 changed pair among 9, the paper's L_cd (margin 0.1, mean over pairs) hardly sees it;
    the projection head's loss averages each class apart and adds a balanced BCE."""
    from objcd_ros.model.change_net import ProjectionChangeNet
    from objcd_ros.model.losses import change_loss, contrastive_loss

    head = ProjectionChangeNet(4, 4, 8)
    d = torch.tensor([0.3] * 8 + [0.3], requires_grad=True)  # the changed pair as close as the others
    unchanged = torch.tensor([1.0] * 8 + [0.0])
    out = type("O", (), {"distance": d})()
    assert float(contrastive_loss(d.detach(), unchanged, 0.1)) == pytest.approx(0.3 * 8 / 9)  # hinge of the changed: 0
    loss = change_loss(head, out, unchanged, 1.0)
    loss.backward()
    assert d.grad[8] < 0 and d.grad[0] > 0  # pushes the changed pair out and the unchanged in
    assert abs(float(d.grad[8])) > 4 * abs(float(d.grad[0]))


@pytest.fixture(scope="module")
def tiny_setup(tmp_path_factory):
    """A small tiny-backbone model file and 8 + 4 synthetic pairs (town 1 / town 2)."""
    from objcd_ros.data import CATEGORIES
    from objcd_ros.model import ModelConfig, OBJCDNet
    from objcd_ros.model.weights import save
    from objcd_ros.train.data import prepare_dataset

    root = tmp_path_factory.mktemp("change_head")
    train = prepare_dataset({"pairs": 8, "seed": 5, "size": "256x128", "town": 1}, root / "train")
    val = prepare_dataset({"pairs": 8, "seed": 6, "size": "256x128", "town": 2, "start": 1000}, root / "val")
    torch.manual_seed(0)
    cfg = ModelConfig(classes=list(CATEGORIES), min_size=128, max_size=256, tiny_channels=[8, 16, 24, 32, 48],
                      tiny_fpn_channels=32, change_hidden=16, score_threshold=0.05)
    w = save(OBJCDNet(cfg, load_pretrained=False).eval(), root / "base" / "default.safetensors")
    return root, w, train, val


def test_cache_rows_are_the_model_own_roi_features(tiny_setup):
    from objcd_ros.data.dataset import load_dataset
    from objcd_ros.model.weights import load
    from objcd_ros.train.change_cache import ChangeCache, build_cache, iterate_balanced

    root, w, train, _ = tiny_setup
    out = build_cache(w, train, root / "cache", variants=2, limit=4, chunk_pairs=2, progress=False)
    c = ChangeCache(out)
    ds = load_dataset(train, load_depth=False)
    m = load(w)
    expect = sum(len(ds[i].matches) for i in range(4))
    assert len(c) == expect and c.variants == 2
    s = ds[3]
    kv = m.encode(s.image0, boxes=s.boxes0, labels=s.labels0)
    lv = m.encode(s.image1, boxes=s.boxes1, labels=s.labels1)
    rows = (c.pairs[:, -1] == 3).nonzero().flatten()
    O1, O2, P1, P2, changed = c.batch(rows)
    assert torch.allclose(O1, kv.O[s.matches[:, 0]], atol=2e-2) and torch.allclose(O2, lv.O[s.matches[:, 1]], atol=2e-2)
    assert changed.tolist() == (s.changed0[s.matches[:, 0]] | s.changed1[s.matches[:, 1]]).tolist()
    J1 = c.batch(rows, torch.ones(len(rows), dtype=torch.long), torch.ones(len(rows), dtype=torch.long))
    assert not torch.allclose(J1[0], O1)  # variant 1: the jittered box of the same object
    assert P1.shape[1:] == (3, 16, 16)
    if c.changed.any() and (~c.changed).any():
        b = next(iterate_balanced(c, 10, 0))
        assert int(c.changed[b].sum()) == 5
    # an interrupted build continues: chunks present are kept as they are
    first = (out / "chunk-0000.safetensors").stat().st_mtime_ns
    build_cache(w, train, out, variants=2, limit=4, chunk_pairs=2, progress=False)
    assert (out / "chunk-0000.safetensors").stat().st_mtime_ns == first
    with pytest.raises(ValueError, match="variants=2"):  # the same folder with other variants: refused
        build_cache(w, train, out, variants=3, limit=4, chunk_pairs=2, progress=False)


def test_cache_photometric_variants_large_pixels_and_joined_folders(tiny_setup):
    """A photometric variant is the exact box on a relit copy of the image (other features, other
    pixels); 32 px patches are stored beside the 16 px ones; two folders load as one cache."""
    from objcd_ros.train.change_cache import ChangeCache, build_cache, photometric

    root, w, train, val = tiny_setup
    x = torch.rand(3, 20, 30)
    y = photometric(x, np.random.default_rng(0))
    assert y.shape == x.shape and 0 <= float(y.min()) and float(y.max()) <= 1 and not torch.allclose(x, y)
    a = build_cache(w, train, root / "photo" / "train", variants=2, photo=1, limit=2, chunk_pairs=2, progress=False)
    b = build_cache(w, val, root / "photo" / "val", variants=2, photo=1, limit=2, chunk_pairs=2, progress=False)
    one, both = ChangeCache(a, pixels32=True), ChangeCache([a, b])
    assert (one.variants, one.photo) == (2, 1) and len(both) == len(one) + len(ChangeCache(b))
    rows = torch.arange(len(one))
    exact = one.batch(rows, torch.zeros_like(rows), torch.zeros_like(rows))
    relit = one.batch(rows, torch.full_like(rows, 2), torch.zeros_like(rows))
    assert exact[2].shape[1:] == (3, 32, 32) and torch.equal(exact[1], relit[1])
    assert not torch.allclose(exact[0], relit[0]) and not torch.allclose(exact[2], relit[2])
    with pytest.raises(ValueError, match="differ"):
        ChangeCache([a, root / "cache"])


def test_train_change_command_writes_a_model_with_a_calibrated_change_probability(tiny_setup):
    from objcd_ros.data.dataset import load_dataset
    from objcd_ros.model.weights import load

    root, w, train, val = tiny_setup
    run = root / "run"
    env = {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    p = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "train-change", "--weights", str(w), "--data",
                        str(train), "--val", str(val), "--out", str(run), "--steps", "6", "--eval-every", "3",
                        "--batch-size", "8", "--variants", "2", "--no-progress"],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "best validation AUC" in p.stdout
    m = load(run / "model" / "default.safetensors")
    assert m.cfg.change_head == "projection" and m.cfg.change_score == "probability" and m.cfg.change_pixels
    base = load(w)
    sd, sb = m.state_dict(), base.state_dict()
    assert all(torch.equal(sd[k], sb[k]) for k in sb if not k.startswith("change_net."))  # only the head is new
    summary = json.loads((run / "summary.json").read_text())
    assert summary["best"]["step"] in (3, 6) and summary["train_pairs"] > 0
    s = load_dataset(val, load_depth=False)[0]
    r = m.infer(m.encode(s.image1, boxes=s.boxes1), m.encode(s.image0, boxes=s.boxes0), s.F)
    assert r.change_scores is not None and len(r.change_scores) == len(r.matches)
    assert ((r.change_scores >= 0) & (r.change_scores <= 1)).all()
    for c in r.changes:
        if c.keyframe_index >= 0 and c.live_index >= 0:
            assert (c.status.name == "CHANGED") == (c.change_score > m.cfg.change_threshold)


def test_change_combiner_features_on_known_cases_and_its_probability():
    """``model/change_combiner.py``: the features of identical and of differing objects, p = sigmoid(w . f + b),
    and the head with a combiner takes its probability from it (and needs the boxes and pixels)."""
    from objcd_ros.model import ModelConfig
    from objcd_ros.model.change_combiner import COMBINER_FEATURES, ChangeCombiner, pair_features
    from objcd_ros.model.change_net import ProjectionChangeNet

    torch.manual_seed(2)
    P = torch.rand(2, 3, 16, 16)
    B = torch.tensor([[0.0, 0.0, 10.0, 20.0], [5.0, 5.0, 45.0, 25.0]])
    same = pair_features(torch.tensor([0.1, 0.2]), B, B, P, P)
    assert same.shape == (2, len(COMBINER_FEATURES))
    assert torch.allclose(same[:, 1:3], torch.zeros(2, 2)) and torch.allclose(same[:, 5], torch.zeros(2))
    assert torch.allclose(same[:, 6], torch.ones(2), atol=1e-5)  # a patch correlates perfectly with itself
    assert torch.allclose(same[:, 3], torch.log(torch.tensor([20.0, 20.0])))
    assert torch.allclose(same[:, 4], same[:, 0] * same[:, 3])
    red, blue = torch.zeros(1, 3, 16, 16), torch.zeros(1, 3, 16, 16)
    red[:, 0], blue[:, 2] = 0.8, 0.8
    f = pair_features(torch.tensor([0.5]), B[:1], torch.tensor([[0.0, 0.0, 20.0, 20.0]]), red, blue)
    assert f[0, 1] == pytest.approx(np.log(2.0)) and f[0, 2] == pytest.approx(np.log(2.0))
    assert f[0, 5] == pytest.approx(np.sqrt(2.0), rel=1e-4)
    with pytest.raises(ValueError, match="length"):
        pair_features(torch.tensor([0.5]), B, B, P, P)
    comb = ChangeCombiner()
    assert torch.allclose(comb(same[:, 0], B, B, P, P), torch.full((2,), 0.5))  # unfitted: no opinion
    w = torch.tensor([1.0, 0.5, 0.1, -0.2, 0.3, 2.0, -1.0])
    comb.set(w, -0.7)
    assert torch.allclose(comb(f[:, 0], B[:1], torch.tensor([[0.0, 0.0, 20.0, 20.0]]), red, blue),
                          torch.sigmoid(f @ w - 0.7))
    with pytest.raises(ValueError, match="finite"):
        comb.set(torch.tensor([float("nan")] * 7), 0.0)
    with pytest.raises(ValueError, match="boxes"):
        comb(same[:, 0], None, B, P, P)
    head = ProjectionChangeNet(8, hidden=4, dim=16, pixels=True, combiner=True).eval()
    head.combiner.set(w, -0.7)
    O1, O2 = torch.randn(2, 8, 7, 7), torch.randn(2, 8, 7, 7)
    out = head(O1, O2, P, P.flip(0), B, B.flip(0))
    assert torch.allclose(out.probability, torch.sigmoid(pair_features(out.distance, B, B.flip(0), P, P.flip(0)) @ w
                                                         - 0.7))
    with pytest.raises(ValueError, match="boxes"):
        head(O1, O2, P, P)
    with pytest.raises(ValueError, match="pixels"):
        ProjectionChangeNet(8, hidden=4, dim=16, pixels=False, combiner=True)
    with pytest.raises(ValueError, match="change_combiner"):
        ModelConfig(change_combiner="mlp")
    with pytest.raises(ValueError, match="change_pixels"):
        ModelConfig(change_head="projection", change_combiner="logistic")


def test_change_combiner_is_finite_on_absurd_finite_boxes():
    """A hostile stored encoding may hold finite boxes whose sides overflow float32: the combiner's
    probability stays finite (a NaN would fail the whole drive's update)."""
    from objcd_ros.model.change_combiner import ChangeCombiner, pair_features

    b1 = torch.tensor([[0.0, -3e38, 10.0, 3e38], [5.0, 5.0, 5.0, 5.0]])
    b2 = torch.tensor([[0.0, 0.0, 10.0, 20.0], [-3e38, 0.0, 3e38, 1e-30]])
    P = torch.rand(2, 3, 16, 16)
    f = pair_features(torch.tensor([0.5, 2.0]), b1, b2, P, P.flip(0))
    assert torch.isfinite(f).all()
    c = ChangeCombiner()
    c.weight.copy_(torch.tensor([1.6775, 0.6388, 0.0379, -0.0585, 0.5237, 4.0568, -1.1247]))
    c.bias.fill_(-1.1786)
    p = c(torch.tensor([0.5, 2.0]), b1, b2, P, P.flip(0))
    assert torch.isfinite(p).all() and ((p >= 0) & (p <= 1)).all()


def test_fit_logistic_recovers_a_separating_direction():
    from objcd_ros.train.change_combiner import fit_logistic
    from objcd_ros.train.metrics import roc_auc

    rng = np.random.default_rng(0)
    y = rng.random(2000) < 0.1  # rare positives, as changed pairs are
    X = np.stack([rng.normal(2.0 * y, 1.0), rng.normal(0, 1, 2000), 100 + rng.normal(-1.0 * y, 1.0)], 1)
    w, b = fit_logistic(X, y, 1e-3)
    assert w[0] > 0 and w[2] < 0 and abs(w[1]) < 0.2 * w[0]
    z = X @ w + b
    assert roc_auc(z, y) > 0.9
    # class-balanced: the two classes' mean logits sit on either side of 0 (p = 0.5 the balanced point)
    assert z[y].mean() > 0 > z[~y].mean()
    with pytest.raises(ValueError, match="changed and unchanged"):
        fit_logistic(X, np.zeros(2000, bool))


def test_fit_combiner_command_and_both_scoring_paths_agree(tiny_setup):
    """``objcd fit-combiner`` on the trained head of the test above: only the two combiner buffers are new,
    the model without a combiner still loads as before, the pipeline's change scores equal the
    combiner's formula, and the map's scorer (``mapping.seams``) gives the same scores for the same pairs."""
    from objcd_ros.data.dataset import load_dataset
    from objcd_ros.mapping import seams
    from objcd_ros.model.change_combiner import pair_features
    from objcd_ros.model.weights import WeightsError, load

    root, _, train, val = tiny_setup
    head_model = root / "run" / "model" / "default.safetensors"
    if not head_model.is_file():
        pytest.skip("needs the train-change test's model")
    out = root / "comb"
    env = {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    p = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "fit-combiner", "--weights", str(head_model),
                        "--data", str(train), "--out", str(out), "--threshold", "0.6", "--no-progress"],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "change combiner on" in p.stdout and "wrote" in p.stdout
    m, base = load(out / "default.safetensors"), load(head_model)
    assert m.cfg.change_combiner == "logistic" and m.cfg.change_threshold == 0.6
    assert base.cfg.change_combiner == "none" and base.change_net.combiner is None
    sd, sb = m.state_dict(), base.state_dict()
    assert set(sd) - set(sb) == {"change_net.combiner.weight", "change_net.combiner.bias"}
    assert all(torch.equal(sd[k], sb[k]) for k in sb)
    assert torch.isfinite(sd["change_net.combiner.weight"]).all() and sd["change_net.combiner.weight"].abs().sum() > 0
    with pytest.raises(WeightsError, match="change_combiner"):
        load(out / "default.safetensors", config=base.cfg)  # a combiner file read with a config without one
    s = load_dataset(val, load_depth=False)[0]
    kv, lv = m.encode(s.image0, boxes=s.boxes0), m.encode(s.image1, boxes=s.boxes1)
    m.cfg.gamma = 0.0
    r = m.infer(lv, kv, s.F)
    assert len(r.matches) > 0
    i, j = torch.as_tensor(r.matches[:, 0]), torch.as_tensor(r.matches[:, 1])
    f = pair_features(torch.as_tensor(r.distances), kv.boxes[i], lv.boxes[j], kv.pixels[i], lv.pixels[j])
    want = torch.sigmoid(f @ sd["change_net.combiner.weight"] + sd["change_net.combiner.bias"]).numpy()
    assert np.allclose(r.change_scores, want, atol=1e-5)
    mapped = seams.change_distances(m, kv, r.matches[:, 0].tolist(), lv, r.matches[:, 1].tolist())
    assert np.allclose(mapped, r.change_scores, atol=1e-5)
    with torch.no_grad():  # no combiner: the head's calibration
        ch = base.change_net(kv.O[i], lv.O[j], kv.pixels[i], lv.pixels[j])
    assert torch.allclose(ch.probability, torch.sigmoid(base.change_net.logit(ch.raw)))
    assert np.allclose(ch.distance.numpy(), r.distances, atol=1e-6)  # the combiner leaves d as it was
    p = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "fit-combiner", "--weights",  # a refit of
                        str(out / "default.safetensors"), "--data", str(train), "--out", str(root / "comb2"),
                        "--threshold", "0.6", "--no-progress"],  # a model that has a combiner already
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    m2 = load(root / "comb2" / "default.safetensors")
    assert torch.allclose(m2.state_dict()["change_net.combiner.weight"], sd["change_net.combiner.weight"],
                          atol=1e-4)  # the same features (the head's distance, not the combiner's output)


def test_eval_reports_the_change_network_on_correctly_matched_gt_pairs(tiny_setup):
    from objcd_ros.data.dataset import load_dataset
    from objcd_ros.model.weights import load
    from objcd_ros.train.evaluate import evaluate_method

    root, w, _, val = tiny_setup
    m = load(w)
    m.cfg.gamma = 0.0
    ds = load_dataset(val, load_depth=False)
    rows = evaluate_method(m, ds, list(range(4)), progress=False, gt_only=True)
    a = rows[-1]
    assert a["set"] == "all" and a["cn_pairs"] > 0
    assert a["cn_pairs"] <= sum(len(ds[i].matches) for i in range(4))
    assert 0.0 <= a["cn_auc"] <= 1.0 or np.isnan(a["cn_auc"])


def test_detect_changes_says_the_model_is_trained_on_synthetic_streets(tmp_path, capsys):
    """Domain honesty (issue 16): a model whose training_data starts with "synthetic" says so on
    stderr and in the JSON; one without it says nothing."""
    import cv2

    from objcd_ros.cli import main
    from objcd_ros.data.generator import SynthConfig, generate_pair
    from objcd_ros.model import ModelConfig, OBJCDNet, domain_note
    from objcd_ros.model.weights import save

    assert domain_note(ModelConfig()) == ""
    assert "synthetic street scenes only" in domain_note(ModelConfig(training_data="synthetic streets"))
    s = generate_pair(3, 7, 2, SynthConfig(width=128, height=64))
    a, b = tmp_path / "live.png", tmp_path / "key.png"
    cv2.imwrite(str(a), s.image1)
    cv2.imwrite(str(b), s.image0)
    torch.manual_seed(0)
    for data, said in (("synthetic street scenes (test)", True), ("", False)):
        cfg = ModelConfig(min_size=64, max_size=128, tiny_channels=[8, 16, 24, 32, 48], tiny_fpn_channels=16,
                          change_hidden=8, training_data=data)
        w = save(OBJCDNet(cfg, load_pretrained=False).eval(), tmp_path / f"m{int(said)}" / "m.safetensors")
        assert main(["detect-changes", str(a), str(b), "--weights", str(w)]) == 0
        out, err = capsys.readouterr()
        assert ("synthetic street scenes only" in err and "objcd train" in err) == said, err
        assert json.loads(out)["model_trained_on"] == (data or None)
