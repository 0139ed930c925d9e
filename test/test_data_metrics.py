"""The paper's matching accuracy and the two trivial matchers."""
import numpy as np
import pytest

from objcd_ros.data.matchers import greedy_nearest, match_colour_histogram, match_nearest_centre
from objcd_ros.data.metrics import AccuracyMeter, matching_accuracy, matching_counts


def test_perfect_prediction_scores_one_including_unmatched():
    gt = [(0, 1), (2, 0)]
    assert matching_counts(gt, gt, 3, 3) == (4, 4)  # 2 matches + (1, phi) + (phi, 2) = n + m - |M|
    assert matching_accuracy(gt, gt, 3, 3) == 1.0


def test_unmatched_pairs_count():
    # gt: nothing matches; predicting nothing is right for all n + m (i, phi) / (phi, j) pairs
    assert matching_counts([], [], 2, 3) == (5, 5)
    # one false match: pair (0, 0) wrong; (1, phi), (phi, 1), (phi, 2) right; total 4 predicted pairs
    assert matching_counts([(0, 0)], [], 2, 3) == (3, 4)


def test_wrong_and_missed_matches():
    gt = [(0, 0), (1, 1)]
    # swapped: both matches wrong, no unmatched pairs predicted
    assert matching_counts([(0, 1), (1, 0)], gt, 2, 2) == (0, 2)
    # one missed: (0,0) right, (1, phi) and (phi, 1) wrong
    assert matching_counts([(0, 0)], gt, 2, 2) == (1, 3)


def test_empty_graphs_and_meter():
    assert matching_accuracy([], [], 0, 0) == 1.0
    m = AccuracyMeter()
    m.update([(0, 0)], [(0, 0)], 1, 1)
    m.update([], [(0, 0)], 1, 1)
    assert (m.correct, m.total) == (1, 3)
    assert m.value == pytest.approx(1 / 3)


def test_invalid_matches_are_rejected():
    with pytest.raises(ValueError, match="one-to-one"):
        matching_counts([(0, 0), (0, 1)], [], 2, 2)
    with pytest.raises(ValueError, match="outside"):
        matching_counts([(0, 5)], [], 2, 2)


def test_greedy_nearest_and_threshold():
    cost = np.array([[0.1, 0.5], [0.2, 0.9], [0.8, 0.3]])
    np.testing.assert_array_equal(greedy_nearest(cost), [[0, 0], [2, 1]])  # row 1 finds no free partner
    np.testing.assert_array_equal(greedy_nearest(cost, 0.2), [[0, 0]])
    np.testing.assert_array_equal(greedy_nearest(cost.T), [[0, 0], [1, 2]])
    assert greedy_nearest(np.zeros((0, 3))).shape == (0, 2)


def test_centre_matcher_follows_boxes():
    b0 = np.array([[0, 0, 10, 10], [50, 50, 60, 60]], dtype=np.float32)
    b1 = b0[::-1] + 2
    assert sorted(map(tuple, match_nearest_centre(b0, b1).tolist())) == [(0, 1), (1, 0)]
    assert len(match_nearest_centre(b0, b1 + 100, max_cost=1.0)) == 0


def test_histogram_matcher_finds_the_same_colours():
    img0 = np.zeros((40, 80, 3), np.uint8)
    img0[:, :40] = (200, 30, 30)
    img0[:, 40:] = (30, 200, 30)
    img1 = img0[:, ::-1].copy()
    boxes = np.array([[0, 0, 40, 40], [40, 0, 80, 40]], dtype=np.float32)
    assert sorted(map(tuple, match_colour_histogram(img0, boxes, img1, boxes).tolist())) == [(0, 1), (1, 0)]
