"""Evaluation metrics on hand-made cases."""
import numpy as np
import pytest

from objcd_ros.train.evaluate import detected_matching_counts
from objcd_ros.train.metrics import APMeter, ChangeMeter, MaskIoUMeter, assign_detections, average_precision


def test_average_precision_cases():
    assert average_precision([0.9, 0.8], [True, True], 2) == pytest.approx(1.0)
    assert average_precision([0.9, 0.8], [False, True], 2) == pytest.approx(0.25)
    assert average_precision([], [], 3) == 0.0 and np.isnan(average_precision([0.5], [False], 0))


def test_ap_meter_classes_and_ignore_regions():
    ap = APMeter(["a", "b"])
    gt = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float)
    dets = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [50, 50, 60, 60]], float)
    ap.update(dets, [0, 0, 1], [0.9, 0.8, 0.7], gt, [0, 1])
    pc = ap.per_class()
    assert pc["a"] == pytest.approx(1.0) and pc["b"] == 0.0  # class b's gt found only by a class-a box
    assert ap.agnostic() == pytest.approx(1.0)  # the false box scores lowest
    ig = APMeter(["a"])
    ig.update(dets, [0, 0, 0], [0.9, 0.8, 0.95], gt, [0, 0], ignore=np.array([[50, 50, 60, 60]], float))
    assert ig.agnostic() == pytest.approx(1.0)  # the top-scoring box sits on an ignore region: not a FP
    no = APMeter(["a"])
    no.update(dets, [0, 0, 0], [0.9, 0.8, 0.95], gt, [0, 0])
    assert no.agnostic() < 1.0


def test_assignment_masks_and_change_counts():
    a = assign_detections(np.array([[0, 0, 10, 10], [1, 1, 10, 10]], float), [0.5, 0.9], np.array([[0, 0, 10, 10]], float))
    assert a.tolist() == [-1, 0]  # greedy by score, each gt once
    mi = MaskIoUMeter()
    mi.update(np.array([[1, 1, 0, 0]]), np.array([[1, 0, 0, 0]]))
    assert mi.value == pytest.approx(0.5 * (1 / 2 + 2 / 3))
    cm = ChangeMeter()
    cm.update(np.array([True, True, False, True]), np.array([0, 1, 2, -1]), np.array([True, False, True]),
              np.array([False, True, False]))
    p, r, f = cm.prf()
    assert (cm.tp, cm.fp, cm.fn, cm.oov_flagged, cm.oov_seen) == (1, 1, 1, 1, 1)
    assert p == pytest.approx(0.5) and r == pytest.approx(0.5) and f == pytest.approx(0.5)
    pooled = ChangeMeter().merge(cm).merge(cm)  # pooling per-pair meters (objcd tune's folds)
    assert (pooled.tp, pooled.fp, pooled.fn, pooled.oov_flagged, pooled.oov_seen) == (2, 2, 2, 2, 2)
    assert pooled.prf() == cm.prf() and cm.tp == 1


def test_detected_matching_counts():
    gt = np.array([[0, 0], [1, 1]])  # plus (2, phi)
    # perfect detections, perfect prediction
    assert detected_matching_counts(np.array([[0, 0], [1, 1]]), np.array([0, 1, 2]), np.array([0, 1]), gt, 3, 2) == (3, 3)
    # object 1 undetected in both views, a false detection in view 1 matched to object 0 of view 0
    c, t = detected_matching_counts(np.array([[0, 1]]), np.array([0, 2]), np.array([0, -1]), gt, 3, 2)
    # pairs: (0, false) wrong, (2, phi) right, (phi, 0) wrong, gt pair (1, 1) missed entirely
    assert (c, t) == (1, 4)
