"""Mesh geometry metrics: Acc, Comp, Chamfer-L1 (cm) and F-score, on the observed region.

Points are sampled uniformly on both surfaces (trimesh) and culled to what the cameras
saw: a point counts if some frame has it in front of the camera, inside the image, and not
behind the observed depth (z <= depth + margin at its pixel; pixels without depth see
nothing). Each point's distance is to the other mesh's surface, not to the other side's
samples (`surface_distance`): between two sample sets a perfect mesh of the street's
41,570 m^2 scored Chamfer-L1 22.7 cm and F@5cm 0.04 against itself at 200k samples (the
room's 170 m^2: 1.4 cm), so the samples' spacing, not the geometry, set the number
(docs/metrics.md).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from panrecon_jax.data import camera
from panrecon_jax.streaming import threaded_map

DepthSource = np.ndarray | Callable[[int], np.ndarray]
METRICS_VERSION = 1  # raise when mesh_metrics' numbers change: stored ones are then recomputed


def observed_mask(points: np.ndarray, *, K: np.ndarray, c2w: np.ndarray, depth: DepthSource,
                  margin_m: float = 0.05, normals: np.ndarray | None = None,
                  workers: int = 1) -> np.ndarray:
    """bool [P]: world points [P, 3] seen by at least one frame (see module docstring).

    K [N, 3, 3], c2w [N, 4, 4]; depth: float [N, H, W] metres (0 = none) or a callable
    frame index -> [H, W]. normals: float [P, 3] outward surface normals, or None; a frame
    sees a point of nonzero normal only from its front (n . (camera - point) > 0), so a face
    lying on another surface (a box's bottom on the floor, a back against a wall) passes the
    depth test but is never seen; zero rows are seen from either side. Loops over frames,
    projecting only points not yet seen; workers > 1 splits the frames into that many runs
    of consecutive frames on threads (streaming.threaded_map) and ORs their masks: the same
    mask, since whether a frame sees a point does not depend on the other points.
    """
    K, c2w = np.asarray(K), np.asarray(c2w)
    if K.ndim != 3 or K.shape[1:] != (3, 3) or c2w.shape != (len(K), 4, 4):
        raise ValueError(f"K must be [N, 3, 3] and c2w [N, 4, 4] with the same N, got "
                         f"{K.shape} and {c2w.shape}")
    if normals is not None:
        if np.shape(normals) != np.shape(points):
            raise ValueError(f"normals {np.shape(normals)} must match points {np.shape(points)}")
        normals = np.asarray(normals, np.float64)
    runs = np.array_split(np.arange(len(K)), max(1, min(int(workers), len(K))))
    seen = np.zeros(len(points), bool)
    for part in threaded_map(lambda j: _seen_in(points, K, c2w, depth, margin_m, normals,
                                                runs[j]), len(runs), workers=len(runs)):
        seen |= part
    return seen


def _seen_in(points: np.ndarray, K: np.ndarray, c2w: np.ndarray, depth: DepthSource,
             margin_m: float, normals: np.ndarray | None, frames: np.ndarray) -> np.ndarray:
    """bool [P]: observed_mask over the frame indices `frames` only."""
    either_side = None if normals is None else ~normals.any(axis=1)
    seen = np.zeros(len(points), bool)
    for i in frames:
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


def surface_distance(points: np.ndarray, mesh: trimesh.Trimesh, *, candidates: int = 8,
                     min_index: int = 100_000, seed: int = 0, chunk: int = 1 << 18) -> np.ndarray:
    """float64 [P]: distance (m) from each point [P, 3] to the surface of `mesh`.

    Exact point-to-triangle distances (trimesh.triangles.closest_point) to the faces of the
    `candidates` nearest points of an index of the mesh (every face's centroid, and
    max(faces, min_index) area-uniform samples, so a few large faces are found too); at
    most the distance to the nearest index point.
    """
    points = np.asarray(points, np.float64)
    if len(points) == 0:
        return np.zeros(0)
    faces = np.asarray(mesh.faces)
    samples, sample_face = trimesh.sample.sample_surface(mesh, max(len(faces), min_index),
                                                         seed=seed)
    index_pts = np.concatenate([np.asarray(mesh.triangles_center), samples])
    index_face = np.concatenate([np.arange(len(faces)), sample_face])
    tree = cKDTree(index_pts)
    tri = np.asarray(mesh.triangles, np.float64)
    k = int(min(candidates, len(index_pts)))
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        p = points[start:start + chunk]
        _, nn = tree.query(p, k=k, workers=1)
        cand = index_face[np.asarray(nn).reshape(len(p), k)]  # [n, k] face ids
        q = np.repeat(p, k, axis=0)
        foot = trimesh.triangles.closest_point(tri[cand.reshape(-1)], q)
        out[start:start + len(p)] = np.linalg.norm(foot - q, axis=1).reshape(len(p), k).min(1)
    return out


def distance_metrics(d_pred: np.ndarray, d_gt: np.ndarray, *, threshold_m: float = 0.05) -> dict:
    """Acc / Comp / Chamfer-L1 (cm), precision, recall, F-score from the distances (m) of
    the predicted points to GT [P] and of the GT points to the prediction [G]."""
    if len(d_pred) == 0 or len(d_gt) == 0:
        raise ValueError(f"need points on both sides, got {len(d_pred)} predicted and "
                         f"{len(d_gt)} GT points (after culling)")
    acc, comp = float(np.mean(d_pred)), float(np.mean(d_gt))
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
    # the two directions are independent: their KD-tree queries and NumPy work run at once
    pairs = ((pred, gt_mesh), (gt, pred_mesh))
    d_pred, d_gt = threaded_map(lambda i: surface_distance(*pairs[i], seed=seed), 2)
    out = distance_metrics(d_pred, d_gt, threshold_m=threshold_m)
    out.update(num_pred_points=int(len(pred)), num_gt_points=int(len(gt)))
    return out
