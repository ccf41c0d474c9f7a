"""Mesh geometry metrics: Acc, Comp, Chamfer-L1 (cm) and F-score, on the observed region.

Points are sampled uniformly on both surfaces (trimesh, the same seed for both, so a mesh
scored against itself gives exactly 0) and both sets are culled to what the cameras saw:
a point counts if some frame has it in front of the camera, inside the image, and not
behind the observed depth (z <= depth + margin at its pixel; pixels without depth see
nothing). Distances are nearest neighbours between the culled sets (scipy cKDTree).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from panrecon_jax.data import camera

DepthSource = np.ndarray | Callable[[int], np.ndarray]


def observed_mask(points: np.ndarray, *, K: np.ndarray, c2w: np.ndarray, depth: DepthSource,
                  margin_m: float = 0.05, normals: np.ndarray | None = None) -> np.ndarray:
    """bool [P]: world points [P, 3] seen by at least one frame (see module docstring).

    K [N, 3, 3], c2w [N, 4, 4]; depth: float [N, H, W] metres (0 = none) or a callable
    frame index -> [H, W]. normals: float [P, 3] outward surface normals, or None; a frame
    sees a point of nonzero normal only from its front (n . (camera - point) > 0), so a face
    lying on another surface (a box's bottom on the floor, a back against a wall) passes the
    depth test but is never seen; zero rows are seen from either side. Loops over frames,
    projecting only points not yet seen.
    """
    K, c2w = np.asarray(K), np.asarray(c2w)
    if K.ndim != 3 or K.shape[1:] != (3, 3) or c2w.shape != (len(K), 4, 4):
        raise ValueError(f"K must be [N, 3, 3] and c2w [N, 4, 4] with the same N, got "
                         f"{K.shape} and {c2w.shape}")
    if normals is not None:
        if np.shape(normals) != np.shape(points):
            raise ValueError(f"normals {np.shape(normals)} must match points {np.shape(points)}")
        normals = np.asarray(normals, np.float64)
        either_side = ~normals.any(axis=1)
    seen = np.zeros(len(points), bool)
    for i in range(len(K)):
        todo = np.flatnonzero(~seen)
        if todo.size == 0:
            break
        d = np.asarray(depth(i) if callable(depth) else depth[i], np.float64)
        if d.ndim != 2:
            raise ValueError(f"depth of frame {i} must be [H, W], got shape {d.shape}")
        h, w = d.shape
        uv, z = camera.project(points[todo], K[i], c2w[i])
        u = np.floor(uv[:, 0] + 0.5).astype(np.int64)
        v = np.floor(uv[:, 1] + 0.5).astype(np.int64)
        inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        if normals is not None:
            facing = np.einsum("ij,ij->i", normals[todo], c2w[i, :3, 3] - points[todo]) > 0
            inside &= facing | either_side[todo]
        dz = d[np.where(inside, v, 0), np.where(inside, u, 0)]
        seen[todo[inside & (dz > 0) & (z <= dz + margin_m)]] = True
    return seen


def _sample(mesh: trimesh.Trimesh, n: int, seed: int, name: str) -> np.ndarray:
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or mesh.area <= 0:
        raise ValueError(f"{name}: expected a non-empty triangle mesh")
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float64)


def point_metrics(pred_pts: np.ndarray, gt_pts: np.ndarray, *, threshold_m: float = 0.05) -> dict:
    """Acc / Comp / Chamfer-L1 (cm), precision, recall, F-score of two point sets [P, 3] (m)."""
    if len(pred_pts) == 0 or len(gt_pts) == 0:
        raise ValueError(f"need points on both sides, got {len(pred_pts)} predicted and "
                         f"{len(gt_pts)} GT points (after culling)")
    d_pred, _ = cKDTree(gt_pts).query(pred_pts, workers=1)
    d_gt, _ = cKDTree(pred_pts).query(gt_pts, workers=1)
    acc, comp = float(d_pred.mean()), float(d_gt.mean())
    precision = float((d_pred < threshold_m).mean())
    recall = float((d_gt < threshold_m).mean())
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return dict(acc_cm=100 * acc, comp_cm=100 * comp, chamfer_l1_cm=50 * (acc + comp),
                fscore_5cm=f, precision=precision, recall=recall, threshold_m=threshold_m)


def mesh_metrics(pred_mesh: trimesh.Trimesh, gt_mesh: trimesh.Trimesh, *, K: np.ndarray,
                 c2w: np.ndarray, depth: DepthSource, n_samples: int, threshold_m: float = 0.05,
                 seed: int = 0, cull_margin_m: float = 0.05, cull: bool = True) -> dict:
    """Acc, Comp, Chamfer-L1 in cm and F-score (fraction) of two world-frame meshes (metres).

    K [N, 3, 3], c2w [N, 4, 4], depth float [N, H, W] or callable frame -> [H, W]: the
    cameras that define the observed region. The F-score key is named for the default
    5 cm; `threshold_m` says which threshold was used. Also returns the kept point counts.
    """
    pred = _sample(pred_mesh, n_samples, seed, "pred_mesh")
    gt = _sample(gt_mesh, n_samples, seed, "gt_mesh")
    if cull:
        pred = pred[observed_mask(pred, K=K, c2w=c2w, depth=depth, margin_m=cull_margin_m)]
        gt = gt[observed_mask(gt, K=K, c2w=c2w, depth=depth, margin_m=cull_margin_m)]
    out = point_metrics(pred, gt, threshold_m=threshold_m)
    out.update(num_pred_points=int(len(pred)), num_gt_points=int(len(gt)))
    return out
