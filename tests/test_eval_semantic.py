"""Semantic metrics on hand-computed cases."""

import numpy as np
import pytest

from panrecon_jax.evaluation import semantic


def test_confusion_rows_are_gt_and_void_gt_is_not_scored():
    gt = np.array([0, 1, 1, 2, 2, 2, 3])
    pred = np.array([1, 1, 0, 2, 2, 1, 3])
    conf = semantic.confusion(pred, gt, 4)
    assert conf.shape == (5, 5) and conf.dtype == np.int64
    assert conf[0, 1] == 1 and conf[2, 1] == 1 and conf[1, 0] == 1 and conf.sum() == 7
    out = semantic.miou_macc(conf)
    # class 1: tp 1, gt 2, pred 2 (the void-GT pixel is not counted) -> IoU 1/3, acc 1/2
    # class 2: tp 2, gt 3, pred 2 -> IoU 2/3, acc 2/3; class 3: 1, 1; class 4 absent
    np.testing.assert_allclose(out["per_class_iou"][1:4], [1 / 3, 2 / 3, 1.0])
    assert np.isnan(out["per_class_iou"][4]) and np.isnan(out["per_class_iou"][0])
    assert out["miou"] == pytest.approx(2 / 3)
    assert out["macc"] == pytest.approx((1 / 2 + 2 / 3 + 1) / 3)
    np.testing.assert_array_equal(out["classes"], [1, 2, 3])


def test_predicted_only_class_counts_zero_only_when_not_present_only():
    gt = np.array([[1, 1]])
    pred = np.array([[1, 4]])
    conf = semantic.confusion(pred, gt, 4)
    assert semantic.miou_macc(conf)["miou"] == pytest.approx(0.5)
    both = semantic.miou_macc(conf, present_only=False)
    assert both["miou"] == pytest.approx(0.25)  # (1/2 + 0) / 2
    assert both["macc"] == pytest.approx(0.5)


def test_perfect_prediction_scores_one_on_frame_stacks():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 6, size=(3, 8, 9)).astype(np.uint16)
    out = semantic.semantic_metrics(gt, gt, 5)
    assert out["miou"] == 1.0 and out["macc"] == 1.0


def test_bad_labels_raise_naming_the_input():
    with pytest.raises(ValueError, match="pred: class ids must lie in 0..3"):
        semantic.confusion(np.array([4]), np.array([1]), 3)
    with pytest.raises(ValueError, match="same shape"):
        semantic.confusion(np.zeros((2, 2), int), np.zeros(4, int), 3)
    with pytest.raises(ValueError, match="gt: expected integer"):
        semantic.confusion(np.zeros(2, int), np.zeros(2), 3)
