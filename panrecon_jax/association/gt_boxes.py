"""REFERENCE, reads ground truth: masks associated through the GT things' 3D boxes.

The Panoptic NeRF setting (Fu et al. 2022) gives the method 3D bounding boxes of the things;
here they are the axis-aligned boxes of the GT mesh's vertices per instance. Each per-frame
thing mask is back-projected with its depth and joins the GT instance whose box holds most of
its points (at least `min_share` of them; otherwise it is dropped). It is an upper
reference for the association, not a method: the pipeline warns when it is used and
eval/metrics.json names it (`association_method`). After the assignment it ends like the
tracking baseline (tracking.vertex_votes), so only the association differs.
"""

from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np

from panrecon_jax.association import visibility
from panrecon_jax.association.graph import thing_masks
from panrecon_jax.data import camera
from panrecon_jax.perception.labels import FrameLabels

WARNING = ("association.method='gt_boxes' is a REFERENCE that reads ground-truth 3D boxes of "
           "the things: its numbers are not a zero-shot method's")


def instance_boxes(vertices: np.ndarray, instance: np.ndarray, thing_vertex: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(GT ids int64 [B], axis-aligned boxes float64 [B, 2, 3] m: min, max) of thing instances.

    vertices float [V, 3] m; instance int [V] (0 = none); thing_vertex bool [V].
    """
    inst = np.where(np.asarray(thing_vertex, bool), np.asarray(instance, np.int64), 0)
    ids = np.unique(inst[inst > 0])
    boxes = np.stack([np.stack([vertices[inst == i].min(0), vertices[inst == i].max(0)])
                      for i in ids]) if ids.size else np.zeros((0, 2, 3))
    return ids, boxes


def assign_masks(K: np.ndarray, c2w: np.ndarray, depth, labels: Sequence[FrameLabels],
                 thing: np.ndarray, boxes: np.ndarray, *,
                 min_share: float, stride: int = 1, rendered_depth=None):
    """(mask_frame, mask_local, mask_class, mask_score, mask_instance) [Q] over all thing masks,
    mask_instance = the index 1..B of the box holding most of the mask's depth points (0: none).

    K [F, 3, 3]; c2w [F, 4, 4]; depth [F, H, W] m; boxes float [B, 2, 3] m (instance_boxes).
    """
    warnings.warn(WARNING, stacklevel=2)
    boxes = np.asarray(boxes, np.float64)
    frames, locals_, classes, scores, inst = [], [], [], [], []
    for f, lab in enumerate(labels):
        ids = thing_masks(lab, thing)
        d = visibility.merged_depth(depth[f], None if rendered_depth is None
                                    else rendered_depth[f])[::stride, ::stride]
        local = lab.instance[::stride, ::stride]
        sel = (d > 0) & np.isin(local, ids)
        v, u = np.nonzero(sel)
        dirs = camera.camera_dirs(visibility.scaled_intrinsics(K[f], stride),
                                  np.stack([u, v], 1).astype(np.float64)) * d[v, u][:, None]
        pts = dirs @ c2w[f][:3, :3].T + c2w[f][:3, 3]
        inside = ((pts[:, None, :] >= boxes[None, :, 0]) & (pts[:, None, :] <= boxes[None, :, 1])
                  ).all(-1)  # [P, B]
        m = local[v, u].astype(np.int64)
        for i in ids:
            rows = m == i
            n = int(rows.sum())
            best = 0
            if n and boxes.shape[0]:
                hits = inside[rows].sum(0)
                b = int(np.argmax(hits))
                if hits[b] >= min_share * n and hits[b] > 0:
                    best = b + 1  # box order gives the ids; association renumbers them
            frames.append(f)
            locals_.append(i)
            classes.append(int(lab.instance_class[i]))
            scores.append(float(lab.instance_score[i]))
            inst.append(best)
    return (np.asarray(frames, np.int64), np.asarray(locals_, np.int64),
            np.asarray(classes, np.int64), np.asarray(scores, np.float64),
            np.asarray(inst, np.int64))
