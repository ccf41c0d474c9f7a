"""The tracking baseline of the paper's ablation: frame-to-frame id propagation by reprojection.

The paper tracks masks with DAVA (a learned video tracker, Cheng et al. 2023); no such model can
run here, so this is its geometric stand-in: every pixel of frame t with depth is
back-projected, moved into frame t-1 by the two poses and read there when the depths agree
(backward warping: no holes), giving frame t-1's associated ids seen from frame t. Frame t's
masks are matched to those ids by IoU (Hungarian, >= match_iou, counted over the pixels the
warp reaches); unmatched masks open new ids. Like any local tracker it cannot re-identify an
object after a frame without it, which is the weakness the graph method removes.
Per-vertex 3D instances: each vertex takes the id most of the pixels it is seen at carry, if
it is seen under thing ids in at least `min_member_ratio` of the frames that label it (the
graph method's rule for thing nodes).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from panrecon_jax.association import visibility
from panrecon_jax.association.graph import thing_masks
from panrecon_jax.association.matching import assign_per_frame
from panrecon_jax.data import camera
from panrecon_jax.perception.labels import FrameLabels


def warp_ids(depth_t: np.ndarray, K_t: np.ndarray, c2w_t: np.ndarray, ids_prev: np.ndarray,
             depth_prev: np.ndarray, K_prev: np.ndarray, c2w_prev: np.ndarray, *,
             tol: float) -> np.ndarray:
    """int64 [H, W] ids of frame t-1 (ids_prev int [H', W']) seen from frame t; -1 = unreached.

    depth_t float [H, W] m, depth_prev float [H', W'] m (0 = none); K, c2w per frame.
    """
    h, w = depth_t.shape
    hp, wp = depth_prev.shape
    out = np.full(h * w, -1, np.int64)
    d = depth_t.reshape(-1).astype(np.float64)
    valid = np.flatnonzero(d > 0)
    d = d[valid]
    uv = np.stack([valid % w, valid // w], 1).astype(np.float64)
    dirs = camera.camera_dirs(K_t, uv)
    # frame t camera -> frame t-1 camera in one rigid transform, applied per coordinate (fast).
    T = np.linalg.inv(np.asarray(c2w_prev, np.float64)) @ np.asarray(c2w_t, np.float64)
    x, y = dirs[:, 0] * d, dirs[:, 1] * d
    pc = [T[i, 0] * x + T[i, 1] * y + T[i, 2] * d + T[i, 3] for i in range(3)]
    z = pc[2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    K_prev = np.asarray(K_prev, np.float64)
    u = np.floor((K_prev[0, 0] * pc[0] + K_prev[0, 1] * pc[1]) / zs + K_prev[0, 2] + 0.5)
    v = np.floor((K_prev[1, 0] * pc[0] + K_prev[1, 1] * pc[1]) / zs + K_prev[1, 2] + 0.5)
    inside = front & (u >= 0) & (u < wp) & (v >= 0) & (v < hp)
    pix = np.where(inside, v * wp + u, 0).astype(np.int64)
    dp = depth_prev.reshape(-1)[pix]
    ok = inside & (dp > 0) & (np.abs(dp - z) <= tol)
    out[valid[ok]] = ids_prev.reshape(-1)[pix[ok]]
    return out.reshape(h, w)


def track(K: np.ndarray, c2w: np.ndarray, depth, labels: Sequence[FrameLabels],
          thing: np.ndarray, *, tol: float, match_iou: float, stride: int = 1,
          rendered_depth=None):
    """Track ids through the frames in order: (mask_frame, mask_local, mask_class, mask_score,
    mask_instance), each [Q] over the thing masks of all frames, ids 1..N (all masks get one).

    K [F, 3, 3]; c2w [F, 4, 4]; depth [F, H, W] m (array or lazy stack); thing bool [C + 1].
    """
    frames, locals_, classes, scores, tracks = [], [], [], [], []
    next_id = 1
    prev = None
    for f, lab in enumerate(labels):
        d = visibility.merged_depth(depth[f], None if rendered_depth is None
                                    else rendered_depth[f])[::stride, ::stride]
        Ks = visibility.scaled_intrinsics(K[f], stride)
        ids = thing_masks(lab, thing)
        inst = lab.instance[::stride, ::stride].astype(np.int64)
        m1 = lab.num_instances + 1
        gid = np.zeros(ids.size, np.int64)
        if prev is not None and ids.size:
            warped = warp_ids(d, Ks, c2w[f], prev[0], prev[1], prev[2], c2w[f - 1], tol=tol)
            reach = warped >= 0
            to_local = np.zeros(m1, np.int64)
            to_local[ids] = np.arange(1, ids.size + 1)
            mloc = to_local[inst[reach]]
            wid = warped[reach]
            n1 = int(wid.max()) + 1 if wid.size else 1
            inter = np.bincount(mloc * n1 + wid, minlength=(ids.size + 1) * n1)
            inter = inter.reshape(ids.size + 1, n1)
            m_area = inter.sum(axis=1)
            w_area = inter.sum(axis=0)
            r, c = np.nonzero(inter[1:, 1:])
            r, c = r + 1, c + 1
            iou = inter[r, c] / np.maximum(m_area[r] + w_area[c] - inter[r, c], 1)
            keep = assign_per_frame(np.zeros(r.size, np.int64), r, c, iou, min_iou=match_iou)
            gid[r[keep] - 1] = c[keep]
        new = gid == 0
        gid[new] = np.arange(next_id, next_id + int(new.sum()))
        next_id += int(new.sum())
        lut = np.zeros(m1, np.int64)
        lut[ids] = gid
        prev = (lut[inst], d, Ks)
        frames.append(np.full(ids.size, f))
        locals_.append(ids)
        classes.append(lab.instance_class[ids].astype(np.int64))
        scores.append(lab.instance_score[ids].astype(np.float64))
        tracks.append(gid)
    cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
    return (cat(frames, np.int64), cat(locals_, np.int64), cat(classes, np.int64),
            cat(scores, np.float64), cat(tracks, np.int64))


def vertex_votes(vertices: np.ndarray, K: np.ndarray, c2w: np.ndarray, depth,
                 labels: Sequence[FrameLabels], mask_frame: np.ndarray, mask_local: np.ndarray,
                 mask_instance: np.ndarray, *, tol: float, min_member_ratio: float,
                 num_classes: int, stride: int = 1, rendered_depth=None):
    """Per-vertex instance int64 [V] (vote of the ids it is seen at) and semantic pixel counts
    int64 [V, C + 1] (see module docstring).

    vertices float64 [V, 3] m; labels: the per-frame labels; mask_*: int [Q] frame, per-frame
    id and global id of every thing mask (as `track` returns them).
    """
    nv = vertices.shape[0]
    keys = []
    labelled = np.zeros(nv, np.int64)
    thing_votes = np.zeros(nv, np.int64)
    sem_counts = np.zeros((nv, num_classes), np.int64)
    n1 = int(mask_instance.max(initial=0)) + 1
    order = np.argsort(mask_frame, kind="stable")
    bounds = np.searchsorted(mask_frame[order], np.arange(len(labels) + 1))
    cols = visibility.columns(vertices)
    for f, lab in enumerate(labels):
        d = visibility.merged_depth(depth[f], None if rendered_depth is None
                                    else rendered_depth[f])[::stride, ::stride]
        Ks = visibility.scaled_intrinsics(K[f], stride)
        idx, pix, _ = visibility.seen_vertices(cols, Ks, c2w[f], d, tol=tol)
        qs = order[bounds[f]:bounds[f + 1]]
        lut = np.zeros(lab.num_instances + 1, np.int64)
        lut[mask_local[qs]] = mask_instance[qs]
        local = lab.instance[::stride, ::stride].reshape(-1)[pix]
        inst = lut[local]
        sem = lab.semantic[::stride, ::stride].reshape(-1)[pix].astype(np.int64)
        labelled[idx[(sem > 0) | (local > 0)]] += 1
        has = inst > 0
        thing_votes[idx[has]] += 1
        keys.append(idx[has] * n1 + inst[has])
        sem_counts += np.bincount(idx * num_classes + sem,
                                  minlength=nv * num_classes).reshape(nv, num_classes)
    out = np.zeros(nv, np.int64)
    if keys:
        key, count = np.unique(np.concatenate(keys), return_counts=True)
        vert, gid = key // n1, key % n1
        srt = np.lexsort((gid, -count, vert))
        first = np.r_[True, vert[srt][1:] != vert[srt][:-1]]
        best_v, best_id = vert[srt][first], gid[srt][first]
        out[best_v] = best_id
    thing = (thing_votes > 0) & (thing_votes >= min_member_ratio * np.maximum(labelled, 1))
    return np.where(thing, out, 0), sem_counts
