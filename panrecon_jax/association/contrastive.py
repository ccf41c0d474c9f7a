"""Contrastive Lift / PVLFF baseline: an instance-embedding field clustered into instances.

No 3D association: the association stage passes perception's per-frame labels on
(linear_assignment.per_frame_labels). Stage 2 trains the instance head's outputs as an
embedding (D = config.field.max_instances) with a supervised-contrastive loss: rays of one
mask together, masks of one frame apart (field/losses.contrastive_mask_loss). At export the
embeddings of the mesh's thing vertices (class = the semantic head's argmax; a random sample
of at most `max_points`) are clustered with scikit-learn's HDBSCAN; every cluster's centre
is its mean unit embedding, its class the majority semantic-head class of its vertices.
Every vertex and pixel then takes the nearest centre by cosine (`fold_centres` turns the
head into centre scores, so export and eval read the instance head as for any method).
"""

from __future__ import annotations

import numpy as np
from sklearn.cluster import HDBSCAN

NONE_LOGIT = -1e4  # slot 0 ("none") of the folded head: never the argmax


def unit(x: np.ndarray) -> np.ndarray:
    """Rows of x [N, D] scaled to unit length (zero rows stay zero)."""
    x = np.asarray(x, np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def cluster_embeddings(embedding: np.ndarray, semantic: np.ndarray, thing: np.ndarray, *,
                       min_cluster_share: float, max_points: int, seed: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(centres float64 [K, D] unit, instance_class int32 [K + 1]) of HDBSCAN's clusters.

    embedding float [V, D] per vertex; semantic int [V] the semantic head's class; thing bool
    [C + 1]. Clusters are ordered by decreasing size; index 0 of the class table is 0.
    """
    sel = np.flatnonzero(np.asarray(thing, bool)[np.asarray(semantic, np.int64)])
    if sel.size > max_points:
        sel = np.sort(np.random.default_rng(seed).choice(sel, max_points, replace=False))
    d = np.asarray(embedding).shape[1]
    if sel.size < 2:
        return np.zeros((0, d)), np.zeros(1, np.int32)
    e = unit(np.asarray(embedding)[sel])
    min_size = max(2, int(round(min_cluster_share * sel.size)))
    lab = HDBSCAN(min_cluster_size=min_size, copy=True).fit(e).labels_
    ids, counts = np.unique(lab[lab >= 0], return_counts=True)
    ids = ids[np.argsort(-counts, kind="stable")]
    centres = np.stack([unit(e[lab == i].mean(0, keepdims=True))[0] for i in ids]) \
        if ids.size else np.zeros((0, d))
    sem = np.asarray(semantic, np.int64)[sel]
    cls = np.zeros(ids.size + 1, np.int32)
    for k, i in enumerate(ids):
        cls[k + 1] = np.bincount(sem[lab == i]).argmax()
    return centres, cls


def fold_centres(instance_head: list[dict], centres: np.ndarray) -> list[dict]:
    """The instance MLP's layers with the last one mapping to [none, cos-score of centre k].

    instance_head: heads.mlp_init layers whose output is the embedding e [D]; centres
    float [K, D] unit. e . c_k ranks centres as cosine does (|e| is common to all k), so the
    argmax of the new outputs [K + 1] is the nearest centre; slot 0 is pinned at NONE_LOGIT.
    """
    last = instance_head[-1]
    c = np.asarray(centres, np.float32).reshape(-1, np.shape(last["w"])[1])
    w = np.asarray(last["w"], np.float32) @ c.T
    b = np.asarray(last["b"], np.float32) @ c.T
    w = np.concatenate([np.zeros((w.shape[0], 1), np.float32), w], 1)
    b = np.concatenate([np.full(1, NONE_LOGIT, np.float32), b])
    return [*instance_head[:-1], {"w": w, "b": b}]
