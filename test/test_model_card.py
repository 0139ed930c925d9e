"""Model card of the shipped model (issue 16): floors on a fixed-seed subset of the held-out town,
rendered in the test's tmp dir, with the model's own settings (nothing overridden).

The floors sit just under what the shipped model measured on this subset (figures in the
comments; docs/results.md has the full held-out figures). A retrained model that is worse
fails here; one that is better should raise the floors.
"""
from __future__ import annotations

import numpy as np
import pytest

PAIRS = 24  # 6 per viewpoint set: 21 s of set-up in the full suite at load 8-9 (2026-12-18 15:00); 3 min at load 12-20
#: the held-out town of docs/results.md: objcd synth --pairs 400 --town 2 --seed 2 --start 100000 (first pairs)
HELDOUT = {"pairs": PAIRS, "seed": 2, "town": 2, "start": 100000}


@pytest.fixture(scope="module")
def card(tmp_path_factory):
    import torch

    from objcd_ros.data.dataset import load_dataset
    from objcd_ros.model import default_weights_path, load_default
    from objcd_ros.train.data import prepare_dataset
    from objcd_ros.train.evaluate import evaluate_method

    if not default_weights_path().is_file():
        pytest.skip("no shipped model in this tree")
    torch.set_num_threads(1)
    root = prepare_dataset(HELDOUT, tmp_path_factory.mktemp("heldout") / "data")
    model = load_default()
    ds = load_dataset(root, load_depth=False)
    with torch.no_grad():
        rows = evaluate_method(model, ds, list(range(len(ds))), progress=False)
    return model, {r["set"]: r for r in rows}


def test_detector_floor(card):
    _, rows = card
    assert rows["all"]["ap50"] >= FLOORS["ap50"], rows["all"]["ap50"]


def test_matching_on_ground_truth_boxes_floor(card):
    _, rows = card
    assert rows["all"]["acc_gt"] >= FLOORS["acc_gt"], rows["all"]["acc_gt"]


def test_change_network_separates_replaced_from_unchanged_objects(card):
    """On the correctly matched ground-truth pairs the shipped change head scores replaced objects
    above unchanged ones and CHANGED fires; the issue-8 model (the paper's head on frozen features, its
    distance thresholded at 0.5) fails this: AUC 0.613 on these pairs, no pair ever CHANGED; so does the
    head without its change combiner (AUC 0.820, P 0.209)."""
    model, rows = card
    a = rows["all"]
    assert model.cfg.change_score == "probability"
    assert a["cn_changed"] >= 10 and a["cn_pairs"] >= 100, a
    assert a["cn_auc"] >= FLOORS["cn_auc"], a["cn_auc"]
    assert a["cn_r"] >= FLOORS["cn_r"] and a["cn_p"] >= FLOORS["cn_p"], (a["cn_p"], a["cn_r"])


def test_object_level_change_detection_floor(card):
    _, rows = card
    assert rows["all"]["change_f1"] >= FLOORS["change_f1"], rows["all"]["change_f1"]


def test_shipped_files_small_safetensors_and_yaml(card):
    from objcd_ros.model import default_weights_path

    model, _ = card
    w = default_weights_path()
    assert w.stat().st_size <= 20e6 and w.with_suffix(".yaml").is_file()
    assert model.cfg.method == "egmnet_dt" and model.cfg.training_data.startswith("synthetic")


# Measured on these 24 pairs with the shipped model (issue 16; 191-220 s on the loaded 2-core machine):
# AP50 0.644 (0.589 with the earlier 100 RPN proposals), acc gt 0.852 (gamma 0.5), change-net AUC 0.813
# (24 changed of 280 correct pairs), CHANGED P 0.225 / R 0.375 (the change head retrained on train +
# train640, docs/results.md "second round"; the first issue-16 head: AUC 0.762, P 0.243 / R 0.375).
# The issue-8 model on the same pairs: acc gt 0.650 (gamma 0.9), change-net AUC 0.613 and R 0.0 (it
# never fired), change F1 0.254.
# 2026-12-25 (affinity_mu 0.3, the assignment scores, score threshold 0.65; docs/results.md "Session of
# 2026-12-25"): acc gt 0.876 (0.852 before), change-net AUC 0.820, CHANGED P 0.209 / R 0.375, change F1
# 0.294, AP50 0.644.
# 2026-12-25, the change combiner (change_combiner: logistic, docs/results.md "The change combiner"): change-net
# AUC 0.912 (0.820 the head alone), CHANGED P 0.333 / R 0.500 (0.209 / 0.375), change F1 0.289 (0.294), AP50
# 0.644 and acc gt 0.876 unchanged.
FLOORS = {"ap50": 0.61, "acc_gt": 0.86, "cn_auc": 0.89, "cn_p": 0.30, "cn_r": 0.45, "change_f1": 0.27}
