"""Instance coverage mCov and mWCov (docs/method.md, Evaluation).

For every GT instance (id > 0), the IoU with the predicted instance (id > 0) of largest
intersection; mCov is their mean, mWCov the mean weighted by GT area. Works on 2D stacks
[N, H, W] (ids must then be consistent across the stack, i.e. scene-global) and on
per-vertex arrays [V]. Pixels outside `gt_valid` count for neither side.
"""

from __future__ import annotations

import numpy as np


def _ids(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "iub":
        raise ValueError(f"{name}: expected integer instance ids, got dtype {a.dtype}")
    flat = a.reshape(-1).astype(np.int64)
    if flat.size and flat.min() < 0:
        raise ValueError(f"{name}: instance ids must be >= 0, got {int(flat.min())}")
    return flat


def coverage(pred_inst: np.ndarray, gt_inst: np.ndarray, *,
             gt_valid: np.ndarray | None = None) -> dict:
    """mCov, mWCov in [0, 1] (nan when GT has no instance).

    pred_inst, gt_inst: integer ids of one shape, 0 = none; gt_valid: bool of that shape
    (e.g. thing pixels only), default everywhere. Returns dict(mcov, mwcov, num_gt,
    per_gt_iou float [G] in the order of gt_ids, gt_ids int [G]).
    """
    if np.shape(pred_inst) != np.shape(gt_inst):
        raise ValueError(f"pred_inst {np.shape(pred_inst)} and gt_inst {np.shape(gt_inst)} "
                         "must have the same shape")
    p = _ids("pred_inst", pred_inst)
    g = _ids("gt_inst", gt_inst)
    if gt_valid is not None:
        if np.shape(gt_valid) != np.shape(gt_inst):
            raise ValueError(f"gt_valid {np.shape(gt_valid)} must match gt_inst "
                             f"{np.shape(gt_inst)}")
        keep = np.asarray(gt_valid, bool).reshape(-1)
        p, g = p[keep], g[keep]
    gt_ids, g_idx, g_area = np.unique(g, return_inverse=True, return_counts=True)
    pr_ids, p_idx, p_area = np.unique(p, return_inverse=True, return_counts=True)
    g_idx, p_idx = g_idx.reshape(-1), p_idx.reshape(-1)
    has_g, has_p = gt_ids > 0, pr_ids > 0
    both = has_g[g_idx] & has_p[p_idx]
    n_p = max(len(pr_ids), 1)
    pair, inter = np.unique(g_idx[both] * n_p + p_idx[both], return_counts=True)
    gi, pi = pair // n_p, pair % n_p
    iou = inter / (g_area[gi] + p_area[pi] - inter)
    # per GT the pair of largest intersection (ties: the larger IoU)
    order = np.lexsort((iou, inter, gi))
    last = np.r_[gi[order][1:] != gi[order][:-1], True] if len(order) else np.zeros(0, bool)
    best = np.zeros(len(gt_ids))
    best[gi[order][last]] = iou[order][last]
    sel = np.flatnonzero(has_g)
    if sel.size == 0:
        return dict(mcov=float("nan"), mwcov=float("nan"), num_gt=0,
                    per_gt_iou=np.zeros(0), gt_ids=gt_ids[sel])
    w = g_area[sel].astype(np.float64)
    return dict(mcov=float(best[sel].mean()), mwcov=float((best[sel] * w).sum() / w.sum()),
                num_gt=int(sel.size), per_gt_iou=best[sel], gt_ids=gt_ids[sel])


def coverage_by_class(pred_inst: np.ndarray, gt_inst: np.ndarray, gt_sem: np.ndarray, *,
                      cov: dict | None = None) -> dict:
    """{class id >= 1: mCov in [0, 1] over the GT instances of that class} (thin things such
    as poles and people hide in the mean over all instances).

    pred_inst, gt_inst, gt_sem: integer ids of one shape; an instance's class is the most
    frequent known GT class (> 0) over its pixels (or vertices); instances on unknown
    pixels only are left out. cov: coverage(pred_inst, gt_inst) if already computed.
    """
    cov = coverage(pred_inst, gt_inst) if cov is None else cov
    return class_means(class_ious(cov, gt_instance_classes(gt_inst, gt_sem)))


def gt_instance_classes(gt_inst: np.ndarray, gt_sem: np.ndarray) -> dict[int, int]:
    """{GT instance id: its most frequent known GT class (> 0)}; ids on unknown pixels only
    are left out. gt_inst, gt_sem: integer ids of one shape."""
    if np.shape(gt_sem) != np.shape(gt_inst):
        raise ValueError(f"gt_sem {np.shape(gt_sem)} and gt_inst {np.shape(gt_inst)} must "
                         "have the same shape")
    g = _ids("gt_inst", gt_inst)
    sem = _ids("gt_sem", gt_sem)
    sel = (g > 0) & (sem > 0)
    gt_ids, g_idx = np.unique(g[sel], return_inverse=True)
    n_cls = int(sem.max(initial=0)) + 1
    votes = np.bincount(g_idx.reshape(-1) * n_cls + sem[sel], minlength=len(gt_ids) * n_cls)
    return dict(zip(gt_ids.tolist(), votes.reshape(len(gt_ids), n_cls).argmax(1).tolist()))


def class_ious(cov: dict, classes_of: dict[int, int]) -> list[tuple[int, float]]:
    """(class id, best IoU) of each GT instance of a coverage() result that has a class."""
    return [(int(classes_of[gid]), float(iou))
            for gid, iou in zip(cov["gt_ids"].tolist(), cov["per_gt_iou"].tolist())
            if gid in classes_of]


def class_means(pairs) -> dict[int, float]:
    """{class id: mean IoU} of (class id, IoU) pairs (class_ious), sorted by class."""
    per: dict[int, list[float]] = {}
    for cls, iou in pairs:
        per.setdefault(cls, []).append(iou)
    return {c: float(np.mean(v)) for c, v in sorted(per.items())}
