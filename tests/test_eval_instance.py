"""mCov / mWCov on hand-computed cases."""

import numpy as np
import pytest

from panrecon_jax.evaluation.instance import coverage, coverage_by_class


def test_coverage_hand_computed_with_and_without_valid_mask():
    gt = np.array([1, 1, 1, 1, 2, 2, 0, 0])
    pred = np.array([5, 5, 5, 6, 6, 6, 6, 0])
    out = coverage(pred, gt)
    # GT1: best #5, IoU 3/4. GT2: #6 has 4 px (one on GT 0), IoU 2/4.
    assert out["mcov"] == pytest.approx((0.75 + 0.5) / 2)
    assert out["mwcov"] == pytest.approx((4 * 0.75 + 2 * 0.5) / 6)
    valid = coverage(pred, gt, gt_valid=gt > 0)
    # outside gt_valid counts for neither side: #6 has 3 px, IoU 2/3
    assert valid["mcov"] == pytest.approx((0.75 + 2 / 3) / 2)


def test_largest_intersection_not_largest_iou_is_chosen():
    gt = np.array([1] * 10 + [0] * 10)
    pred = np.array([3] * 6 + [4] * 4 + [3] * 10)
    # #3 intersects 6 (IoU 6/20), #4 intersects 4 (IoU 4/10): coverage takes #3
    assert coverage(pred, gt)["mcov"] == pytest.approx(0.3)


def test_2d_stack_equals_flattened_vertices():
    rng = np.random.default_rng(2)
    gt = rng.integers(0, 5, size=(3, 7, 8))
    pred = rng.integers(0, 6, size=(3, 7, 8))
    a, b = coverage(pred, gt), coverage(pred.ravel(), gt.ravel())
    assert a["mcov"] == b["mcov"] and a["mwcov"] == b["mwcov"] and a["num_gt"] == 4
    assert 0 <= a["mcov"] <= 1


def test_no_prediction_covers_nothing_and_no_gt_is_nan():
    gt = np.array([1, 1, 2])
    assert coverage(np.zeros(3, int), gt)["mcov"] == 0.0
    assert np.isnan(coverage(gt, np.zeros(3, int))["mcov"])
    with pytest.raises(ValueError, match="same shape"):
        coverage(gt, gt[:2])


def test_coverage_by_class_averages_each_class_over_its_own_instances():
    # GT 1 and 2 are poles (class 7), GT 3 a car (class 4) whose last pixel is labelled pole
    gt = np.array([1, 1, 2, 2, 3, 3, 3, 3, 0])
    sem = np.array([7, 7, 7, 7, 4, 4, 4, 7, 1])
    pred = np.array([5, 5, 0, 0, 6, 6, 6, 6, 6])
    per = coverage_by_class(pred, gt, sem)
    # pole 1: IoU 1, pole 2: nothing; the car: #6 has 5 px, 4 on it, IoU 4/5
    assert per == pytest.approx({7: 0.5, 4: 0.8})
    assert np.mean([1.0, 0.0, 0.8]) == pytest.approx(coverage(pred, gt)["mcov"])
    with pytest.raises(ValueError, match="same shape"):
        coverage_by_class(pred, gt, sem[:-1])
    # an instance on unknown (class 0) pixels only has no class to be counted under
    assert coverage_by_class(np.array([1, 1, 0]), np.array([3, 3, 0]),
                             np.array([0, 0, 2])) == {}
