"""Scene-level PQ on a hand-computed scene (classes: 1 wall stuff, 2 chair, 3 table, 4 lamp)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from panrecon_jax.evaluation.panoptic import panoptic_quality

THING = np.array([False, False, True, True, True])


def _scene():
    """27 pixels as 3 frames of 1x9; see the comments for what each run tests."""
    gt_sem, gt_inst, p_sem, p_inst = (np.zeros(27, np.int64) for _ in range(4))
    # 0-9: GT chair #1, split by the prediction into chair #5 (6 px) and chair #6 (4 px)
    gt_sem[0:10], gt_inst[0:10] = 2, 1
    p_sem[0:10], p_inst[0:6], p_inst[6:10] = 2, 5, 6
    # 10-11: GT void under chair #5: left out of the union, so IoU(5, 1) = 6/10 (not 6/12)
    p_sem[10:12], p_inst[10:12] = 2, 5
    # 12-19: wall (stuff) with different ids on both sides: one segment each, IoU 1
    gt_sem[12:20], gt_inst[12:20] = 1, [1, 1, 1, 1, 2, 2, 2, 2]
    p_sem[12:20], p_inst[12:20] = 1, [3, 3, 4, 4, 4, 4, 3, 3]
    # 20-23: GT table #2, absent from the prediction (predicted class 0): FN
    gt_sem[20:24], gt_inst[20:24] = 3, 2
    # 24-26: predicted chair #7 entirely on GT void: not a false positive
    p_sem[24:27], p_inst[24:27] = 2, 7
    return [a.reshape(3, 1, 9) for a in (p_sem, p_inst, gt_sem, gt_inst)]


def test_panoptic_lifting_protocol_hand_computed():
    out = panoptic_quality(*_scene(), thing_mask=THING, protocol="panoptic_lifting")
    # wall: TP IoU 1 -> PQ 1. chair: TP (IoU 0.6) + FP (#6, IoU 0.4) -> PQ 0.6 / 1.5 = 0.4,
    # SQ 0.6, RQ 2/3. table: FN only -> 0. lamp: no segment at all -> not averaged.
    assert out["per_class"][1]["pq"] == pytest.approx(1.0)
    assert out["per_class"][2] == dict(pq=pytest.approx(0.4), sq=pytest.approx(0.6),
                                       rq=pytest.approx(2 / 3), tp=1, fp=1, fn=0)
    assert out["per_class"][3] == dict(pq=0.0, sq=0.0, rq=0.0, tp=0, fp=0, fn=1)
    assert 4 not in out["per_class"]
    assert out["pq"] == pytest.approx((1 + 0.4 + 0) / 3)
    assert out["sq"] == pytest.approx((1 + 0.6 + 0) / 3)
    assert out["rq"] == pytest.approx((1 + 2 / 3 + 0) / 3)
    assert (out["tp"], out["fp"], out["fn"]) == (2, 1, 1)
    assert out["pq_st"] == pytest.approx(1.0) and out["pq_th"] == pytest.approx(0.2)
    assert out["protocol"] == "panoptic_lifting"


def test_authors_protocol_counts_absent_classes_zero():
    out = panoptic_quality(*_scene(), thing_mask=THING, protocol="authors")
    # same matches (one-to-one: #6 stays FP though IoU 0.4 > 0.1); lamp counts 0: 1.4 / 4
    assert out["pq"] == pytest.approx(1.4 / 4)
    assert out["per_class"][4]["pq"] == 0.0
    assert (out["tp"], out["fp"], out["fn"]) == (2, 1, 1)


def test_low_iou_match_only_under_authors_threshold():
    gt_sem = np.array([3] * 10 + [0])
    gt_inst = np.array([1] * 10 + [0])
    p_sem = np.array([3] * 3 + [0] * 8)
    p_inst = np.array([9] * 3 + [0] * 8)
    thing = THING[:4]
    pl = panoptic_quality(p_sem, p_inst, gt_sem, gt_inst, thing_mask=thing)
    au = panoptic_quality(p_sem, p_inst, gt_sem, gt_inst, thing_mask=thing, protocol="authors")
    # IoU 3/10: PL sees FP + FN (PQ 0 over the one class table); authors a TP of IoU 0.3,
    # averaged with wall and chair (absent, 0): 0.3 / 3
    assert pl["pq"] == 0.0 and (pl["fp"], pl["fn"]) == (1, 1)
    assert au["per_class"][3]["pq"] == pytest.approx(0.3)
    assert au["pq"] == pytest.approx(0.1)


def test_perfect_prediction_with_permuted_ids_is_one():
    rng = np.random.default_rng(1)
    gt_sem = rng.integers(1, 5, size=(4, 6, 6))
    gt_inst = np.where(THING[gt_sem], rng.integers(1, 4, size=gt_sem.shape), 0)
    perm = np.array([0, 7, 3, 11])
    out = panoptic_quality(gt_sem, perm[gt_inst], gt_sem, gt_inst, thing_mask=THING)
    assert out["pq"] == pytest.approx(1.0) and out["fp"] == 0 and out["fn"] == 0


def test_bad_inputs_raise():
    a = np.zeros((2, 3), int)
    with pytest.raises(ValueError, match="protocol"):
        panoptic_quality(a, a, a, a, thing_mask=THING, protocol="coco")
    with pytest.raises(ValueError, match="share one shape"):
        panoptic_quality(a, a, a, a[:1], thing_mask=THING)
    with pytest.raises(ValueError, match="gt_sem: class ids"):
        panoptic_quality(a, a, a + 5, a, thing_mask=THING)


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=15)
def test_pq_is_sq_times_rq_per_class_and_ignores_id_values(seed):
    rng = np.random.default_rng(seed)
    shape = (2, 5, 6)
    gt_sem = rng.integers(0, 5, size=shape)
    gt_inst = np.where(THING[gt_sem], rng.integers(0, 3, size=shape), 0)
    p_sem = np.where(rng.uniform(size=shape) < 0.7, gt_sem, rng.integers(0, 5, size=shape))
    p_inst = np.where(rng.uniform(size=shape) < 0.8, gt_inst, rng.integers(0, 4, size=shape))
    for protocol in ("panoptic_lifting", "authors"):
        out = panoptic_quality(p_sem, p_inst, gt_sem, gt_inst, thing_mask=THING,
                               protocol=protocol)
        assert 0 <= out["pq"] <= out["sq"] + 1e-12 <= 1 + 1e-12
        for c in out["per_class"].values():
            assert c["pq"] == pytest.approx(c["sq"] * c["rq"])
        relabel = np.array([0, 9, 4, 70, 2])  # injective: the same segments, other ids
        again = panoptic_quality(p_sem, relabel[p_inst], gt_sem, gt_inst, thing_mask=THING,
                                 protocol=protocol)
        assert again["pq"] == pytest.approx(out["pq"]) and again["tp"] == out["tp"]
