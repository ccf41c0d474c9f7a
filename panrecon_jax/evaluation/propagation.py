"""Label propagation scores: hide a class in a region, the nearest-known-label baseline, accuracy.

The paper's claim (Label Propagation): points unknown in every frame get their class through
the distilled DINOv2 features. To measure it, one class is made unknown in every frame inside
a world region (a half-space), so its objects there are never labelled; a method is then
scored on those hidden pixels. The baseline fills each unknown pixel with the label of the
nearest labelled 3D point (back-projected pixels of all frames): what geometry alone gives.

Axis convention: label stacks are [N, H, W] (frames, rows, columns); `points` float64
[N, H, W, 3] are the world points of the pixels (metres, NaN where depth is missing).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from panrecon_jax.data import camera


def pixel_points(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """float64 [N, H, W, 3] world points of every pixel; NaN where depth [N, H, W] is 0.

    K float [N, 3, 3], c2w float [N, 4, 4] OpenCV camera-to-world; depth is z-depth in metres.
    """
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 3:
        raise ValueError(f"depth must be [N, H, W], got {depth.shape}")
    n, h, w = depth.shape
    K, c2w = np.asarray(K, np.float64), np.asarray(c2w, np.float64)
    if K.shape != (n, 3, 3) or c2w.shape != (n, 4, 4):
        raise ValueError(f"K must be [{n}, 3, 3] and c2w [{n}, 4, 4], got {K.shape}, {c2w.shape}")
    uv = camera.pixel_grid(h, w).reshape(-1, 2)
    d_cam = np.stack([camera.camera_dirs(K[i], uv) for i in range(n)])  # [N, HW, 3], z = 1
    pts = np.einsum("nij,npj->npi", c2w[:, :3, :3], d_cam * depth.reshape(n, -1, 1))
    pts = pts + c2w[:, None, :3, 3]
    valid = (depth > 0) & np.isfinite(depth)
    return np.where(valid[..., None], pts.reshape(n, h, w, 3), np.nan)


def half_space(points: np.ndarray, *, axis: int, threshold: float) -> np.ndarray:
    """bool [...]: points [..., 3] with coordinate `axis` above `threshold` (NaN: False)."""
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2 (x, y, z), got {axis}")
    with np.errstate(invalid="ignore"):
        return np.asarray(points)[..., axis] > threshold


def hide_class(semantic: np.ndarray, instance: np.ndarray, region: np.ndarray, *,
               class_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(semantic, instance, hidden) with class_id set unknown (0) inside region in every frame.

    semantic, instance uint16 [N, H, W]; region bool [N, H, W]. hidden is bool [N, H, W]:
    the pixels made unknown. Their instance id is dropped too (0 = none).
    """
    semantic, instance, region = np.asarray(semantic), np.asarray(instance), np.asarray(region)
    if not semantic.shape == instance.shape == region.shape:
        raise ValueError(f"semantic, instance and region must share [N, H, W], got "
                         f"{semantic.shape}, {instance.shape}, {region.shape}")
    hidden = region & (semantic == class_id)
    return (np.where(hidden, 0, semantic).astype(np.uint16),
            np.where(hidden, 0, instance).astype(np.uint16), hidden)


def nearest_known_labels(points: np.ndarray, semantic: np.ndarray,
                         query: np.ndarray) -> np.ndarray:
    """int64 [Q]: the class of the nearest labelled 3D point to each query point [Q, 3].

    points float [..., 3] (NaN = no depth) with semantic int [...] (0 = unknown): every
    labelled pixel with depth is a candidate, from all frames at once (cKDTree).
    """
    points = np.asarray(points, np.float64)
    semantic = np.asarray(semantic)
    if points.shape[:-1] != semantic.shape or points.shape[-1] != 3:
        raise ValueError(f"points must be [..., 3] over semantic's {semantic.shape}, got "
                         f"{points.shape}")
    known = (semantic > 0) & np.isfinite(points).all(-1)
    if not known.any():
        raise ValueError("nearest_known_labels: no labelled pixel with depth")
    query = np.asarray(query, np.float64).reshape(-1, 3)
    _, idx = cKDTree(points[known]).query(query)
    return semantic[known][idx].astype(np.int64)


def class_scores(pred: np.ndarray, gt: np.ndarray, hidden: np.ndarray, *,
                 class_id: int) -> dict[str, float]:
    """Scores of predicted labels pred int [P] against gt int [P] on evaluation pixels.

    hidden bool [P] marks the pixels whose class_id label was hidden. Returns
    hidden_acc (share of hidden pixels predicted class_id: the propagation itself),
    class_iou (IoU of class_id over all evaluation pixels with a GT class, so predicting
    class_id everywhere does not pay) and acc (all evaluation pixels with a GT class).
    """
    pred, gt, hidden = np.asarray(pred), np.asarray(gt), np.asarray(hidden, bool)
    if not pred.shape == gt.shape == hidden.shape or pred.ndim != 1:
        raise ValueError(f"pred, gt, hidden must be [P], got {pred.shape}, {gt.shape}, "
                         f"{hidden.shape}")
    if not hidden.any():
        raise ValueError(f"no hidden pixel of class {class_id} among the evaluation pixels")
    scored = gt > 0
    p, g = pred[scored] == class_id, gt[scored] == class_id
    union = np.sum(p | g)
    return {"hidden_acc": float(np.mean(pred[hidden] == class_id)),
            "class_iou": float(np.sum(p & g) / union) if union else 0.0,
            "acc": float(np.mean(pred[scored] == gt[scored]))}
