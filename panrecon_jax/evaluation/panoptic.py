"""Scene-level panoptic quality PQ^s, SQ, RQ (Panoptic Lifting; docs/method.md, Evaluation).

Inputs are label stacks of all test frames of a scene (any shape, e.g. [N, H, W]); they
are concatenated, so a segment is a (class, id) pair across the whole scene. Stuff classes
are one segment per class (ids ignored). Predicted class 0 is "no prediction" (no segment);
GT class 0 is void: it is left out of every union, and an unmatched prediction lying more
than half on void is not a false positive. A thing pixel with instance id 0 belongs to
segment (class, 0) like any other id.

Protocols (every report names the one it used):
- "panoptic_lifting": match = same class and IoU > 0.5; class means over the classes that
  have any segment (GT or prediction).
- "authors": match = same class and IoU > 0.1 (one-to-one, Hungarian on IoU); class means over
  every class 1..C of the registry, so a class with no TP (absent from the prediction, or from
  both) counts 0.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from panrecon_jax.evaluation.semantic import check_labels

PROTOCOLS = {"panoptic_lifting": 0.5, "authors": 0.1}
_ID_BITS = 32


def _segments(sem: np.ndarray, inst: np.ndarray, thing: np.ndarray, valid: np.ndarray):
    """Segment index int64 [P] (-1 where invalid), class int64 [S], area int64 [S]."""
    key = (sem << _ID_BITS) | np.where(thing[sem], inst, 0)
    uniq, index = np.unique(key[valid], return_inverse=True)
    seg = np.full(sem.shape, -1, np.int64)
    seg[valid] = index.reshape(-1)
    area = np.bincount(index.reshape(-1), minlength=len(uniq)).astype(np.int64)
    return seg, (uniq >> _ID_BITS).astype(np.int64), area


def _match(iou: np.ndarray, pi: np.ndarray, gi: np.ndarray, threshold: float):
    """One-to-one matched (pred, gt, iou) among candidate pairs with IoU > threshold."""
    ok = iou > threshold
    pi, gi, iou = pi[ok], gi[ok], iou[ok]
    if threshold >= 0.5 or len(iou) == 0:  # IoU > 0.5 pairs are unique on both sides
        return pi, gi, iou
    up, rp = np.unique(pi, return_inverse=True)
    ug, rg = np.unique(gi, return_inverse=True)
    m = np.zeros((len(up), len(ug)))
    m[rp, rg] = iou
    rows, cols = linear_sum_assignment(m, maximize=True)
    keep = m[rows, cols] > threshold
    return up[rows[keep]], ug[cols[keep]], m[rows[keep], cols[keep]]


def panoptic_quality(pred_sem: np.ndarray, pred_inst: np.ndarray, gt_sem: np.ndarray,
                     gt_inst: np.ndarray, *, thing_mask: np.ndarray,
                     protocol: str = "panoptic_lifting") -> dict:
    """PQ, SQ, RQ in [0, 1] of a scene's predicted panoptic labels against GT.

    pred_sem, pred_inst, gt_sem, gt_inst: integer arrays of one shape ([N, H, W] test frames
    or [V] vertices); thing_mask: bool [C+1], True for thing classes (index 0 = void).
    Returns dict(pq, sq, rq, pq_th, pq_st, per_class {class: dict(pq, sq, rq, tp, fp, fn)},
    protocol, iou_threshold, tp, fp, fn, classes (the classes averaged)).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, got {protocol!r}")
    shapes = {np.shape(a) for a in (pred_sem, pred_inst, gt_sem, gt_inst)}
    if len(shapes) != 1:
        raise ValueError(f"pred_sem, pred_inst, gt_sem, gt_inst must share one shape, got "
                         f"{[np.shape(a) for a in (pred_sem, pred_inst, gt_sem, gt_inst)]}")
    thing = np.asarray(thing_mask, bool)
    if thing.ndim != 1 or thing.size < 2:
        raise ValueError(f"thing_mask must be bool [C+1] with C >= 1, got shape {thing.shape}")
    thing = thing.copy()
    thing[0] = False
    num_classes = thing.size - 1
    threshold = PROTOCOLS[protocol]
    ps = check_labels("pred_sem", pred_sem, num_classes)
    gs = check_labels("gt_sem", gt_sem, num_classes)
    pinst = np.asarray(pred_inst).reshape(-1).astype(np.int64)
    ginst = np.asarray(gt_inst).reshape(-1).astype(np.int64)
    for name, a in (("pred_inst", pinst), ("gt_inst", ginst)):
        if a.size and (a.min() < 0 or a.max() >= 1 << _ID_BITS):
            raise ValueError(f"{name}: instance ids must lie in 0..2^32-1")

    gt_valid = gs > 0
    p_seg, p_cls, p_area = _segments(ps, pinst, thing, ps > 0)
    g_seg, g_cls, g_area = _segments(gs, ginst, thing, gt_valid)
    n_p, n_g = len(p_cls), len(g_cls)
    p_void = np.bincount(p_seg[(p_seg >= 0) & ~gt_valid], minlength=n_p)

    both = (p_seg >= 0) & (g_seg >= 0)
    pair, inter = np.unique(p_seg[both] * max(n_g, 1) + g_seg[both], return_counts=True)
    pi, gi = pair // max(n_g, 1), pair % max(n_g, 1)
    same = p_cls[pi] == g_cls[gi]
    pi, gi, inter = pi[same], gi[same], inter[same]
    union = p_area[pi] + g_area[gi] - inter - p_void[pi]
    mp, mg, miou = _match(inter / union, pi, gi, threshold)

    n_cls = num_classes + 1
    tp = np.bincount(g_cls[mg], minlength=n_cls)
    iou_sum = np.bincount(g_cls[mg], weights=miou, minlength=n_cls)
    p_matched = np.zeros(n_p, bool)
    p_matched[mp] = True
    g_matched = np.zeros(n_g, bool)
    g_matched[mg] = True
    fp_seg = ~p_matched & (p_void <= 0.5 * p_area)
    fp = np.bincount(p_cls[fp_seg], minlength=n_cls)
    fn = np.bincount(g_cls[~g_matched], minlength=n_cls)

    denom = tp + 0.5 * fp + 0.5 * fn
    pq_c = np.where(denom > 0, iou_sum / np.maximum(denom, 1e-12), 0.0)
    sq_c = np.where(tp > 0, iou_sum / np.maximum(tp, 1), 0.0)
    rq_c = np.where(denom > 0, tp / np.maximum(denom, 1e-12), 0.0)
    cls_ids = np.arange(n_cls)
    if protocol == "authors":
        averaged = cls_ids >= 1
    else:
        averaged = (cls_ids >= 1) & (denom > 0)
    classes = np.flatnonzero(averaged)

    def mean(values, sel):
        return float(values[sel].mean()) if sel.any() else float("nan")

    per_class = {int(c): dict(pq=float(pq_c[c]), sq=float(sq_c[c]), rq=float(rq_c[c]),
                              tp=int(tp[c]), fp=int(fp[c]), fn=int(fn[c])) for c in classes}
    return dict(pq=mean(pq_c, averaged), sq=mean(sq_c, averaged), rq=mean(rq_c, averaged),
                pq_th=mean(pq_c, averaged & thing), pq_st=mean(pq_c, averaged & ~thing),
                per_class=per_class, protocol=protocol, iou_threshold=threshold,
                tp=int(tp.sum()), fp=int(fp.sum()), fn=int(fn.sum()), classes=classes)
