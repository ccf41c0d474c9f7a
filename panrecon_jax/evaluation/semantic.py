"""Semantic segmentation metrics: confusion matrix, mIoU and mAcc (docs/method.md, Evaluation).

Label convention: id 0 is void/unknown, classes are 1..C. Ground-truth void pixels are
kept in row 0 of the confusion matrix but never scored; a prediction of 0 on a labelled
pixel is a miss (it lands in column 0). Scores are fractions in [0, 1].
"""

from __future__ import annotations

import numpy as np


def check_labels(name: str, labels: np.ndarray, num_classes: int) -> np.ndarray:
    """int64 flat copy of `labels`, or a ValueError naming `name` if an id is outside 0..C."""
    arr = np.asarray(labels)
    if arr.dtype.kind not in "iub":
        raise ValueError(f"{name}: expected integer class ids, got dtype {arr.dtype}")
    flat = arr.reshape(-1).astype(np.int64)
    if flat.size and (flat.min() < 0 or flat.max() > num_classes):
        raise ValueError(f"{name}: class ids must lie in 0..{num_classes}, "
                         f"got {int(flat.min())}..{int(flat.max())}")
    return flat


def confusion(pred: np.ndarray, gt: np.ndarray, num_classes: int) -> np.ndarray:
    """int64 [C+1, C+1] counts, rows = GT id, columns = predicted id.

    pred, gt: integer arrays of the same shape (any: [N, H, W] frames or [V] vertices),
    ids in 0..num_classes.
    """
    if np.shape(pred) != np.shape(gt):
        raise ValueError(f"pred {np.shape(pred)} and gt {np.shape(gt)} must have the same shape")
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}")
    p = check_labels("pred", pred, num_classes)
    g = check_labels("gt", gt, num_classes)
    n = num_classes + 1
    return np.bincount(g * n + p, minlength=n * n).reshape(n, n).astype(np.int64)


def miou_macc(conf: np.ndarray, *, present_only: bool = True) -> dict:
    """mIoU and mAcc from a confusion matrix (rows GT), void row/column 0 not scored.

    present_only=True averages over classes present in GT (the usual protocol);
    False averages over classes present in GT or prediction (a predicted-only class
    scores IoU 0, and is left out of mAcc, which is undefined for it).
    Returns dict(miou, macc, per_class_iou float [C+1] (nan where not averaged, and at 0),
    per_class_acc float [C+1], classes int [K] (the classes averaged)).
    """
    conf = np.asarray(conf, np.int64)
    if conf.ndim != 2 or conf.shape[0] != conf.shape[1] or conf.shape[0] < 2:
        raise ValueError(f"confusion matrix must be square [C+1, C+1] with C >= 1, "
                         f"got {conf.shape}")
    labelled = conf[1:]  # GT-void pixels excluded from scoring
    tp = np.diag(conf)[1:].astype(np.float64)
    gt_area = labelled.sum(1).astype(np.float64)
    pred_area = labelled[:, 1:].sum(0).astype(np.float64)
    union = gt_area + pred_area - tp
    present = gt_area > 0 if present_only else union > 0
    iou = np.full(conf.shape[0], np.nan)
    acc = np.full(conf.shape[0], np.nan)
    iou[1:] = np.where(present, tp / np.maximum(union, 1), np.nan)
    acc[1:] = np.where(gt_area > 0, tp / np.maximum(gt_area, 1), np.nan)
    acc[1:][~present] = np.nan
    classes = np.flatnonzero(present) + 1
    if classes.size == 0:
        return dict(miou=float("nan"), macc=float("nan"), per_class_iou=iou,
                    per_class_acc=acc, classes=classes)
    return dict(miou=float(np.nanmean(iou[classes])), macc=float(np.nanmean(acc[classes])),
                per_class_iou=iou, per_class_acc=acc, classes=classes)


def semantic_metrics(pred: np.ndarray, gt: np.ndarray, num_classes: int, *,
                     present_only: bool = True) -> dict:
    """mIoU and mAcc of label arrays directly: `miou_macc(confusion(pred, gt, C))`."""
    return miou_macc(confusion(pred, gt, num_classes), present_only=present_only)
