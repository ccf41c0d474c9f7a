"""One object is one piece of surface: a 3D instance's large mesh-disconnected parts get ids of their own.

Why (docs/method.md, "Disconnected parts of an instance"): a detector's persistent bleed
gives an object's id to a patch of the wall beside it in most views, and two chairs that one
mask covers in most views share one id. On the stage-1 mesh such a patch, or the second chair,
is not connected to the rest of the instance through the instance's own surface. Every part
of an instance that is not its largest, and holds at least `min_share` of its vertices, takes
a new id (N + 1, ...) with the instance's class; smaller parts (a leg the mesh cut off, a
fragment) keep the id. Only the 3D labels change: the frames keep their ids, so stage 2
trains on the same labels.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph


def _touching_vertices(vertices: np.ndarray) -> np.ndarray:
    """int64 [P, 2]: pairs of vertices at the same position (to 1 um), each with the first of
    its position; a mesh of unwelded faces (a box's sides) touches through them."""
    key = np.round(np.asarray(vertices, np.float64) * 1e6).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    other = first[inv.reshape(-1)]
    dup = np.flatnonzero(other != np.arange(key.shape[0]))
    return np.stack([dup, other[dup]], 1)


def split_disconnected(node_instance: np.ndarray, instance_class: np.ndarray,
                       segment: np.ndarray, edges: np.ndarray, vertices: np.ndarray, *,
                       min_share: float):
    """(node_instance int64 [S], instance_class int64 [N' + 1], parent int64 [N' + 1], parts
    split off int): parent[i] is the id a split id came from (i itself for the old ids).

    node_instance int [S] (0 = none) and instance_class int [N + 1] of the superfaces;
    segment int [V] superface of each vertex; edges int [E, 2] mesh edges (vertex ids);
    vertices float [V, 3] m. Parts are connected components of the superfaces of one
    instance over the mesh edges and the shared vertex positions between them, sized in
    vertices. min_share <= 0 turns the step off.
    """
    inst = np.asarray(node_instance, np.int64).copy()
    cls = np.asarray(instance_class, np.int64).copy()
    parent = np.arange(cls.shape[0])
    if min_share <= 0 or not (inst > 0).any():
        return inst, cls, parent, 0
    segment = np.asarray(segment, np.int64)
    s = inst.shape[0]
    links = np.concatenate([np.asarray(edges, np.int64).reshape(-1, 2),
                            _touching_vertices(vertices)])
    a, b = segment[links[:, 0]], segment[links[:, 1]]
    keep = (a != b) & (inst[a] == inst[b]) & (inst[a] > 0)
    graph = sp.coo_matrix((np.ones(int(keep.sum())), (a[keep], b[keep])), shape=(s, s))
    _, part = csgraph.connected_components(graph, directed=False)
    size = np.bincount(segment, minlength=s).astype(np.int64)  # vertices per superface
    part_size = np.bincount(part, weights=size, minlength=s)
    inst_size = np.bincount(inst, weights=size, minlength=int(inst.max()) + 1)
    parts = np.unique(part[inst > 0])
    owner = np.zeros(s, np.int64)
    owner[part[inst > 0]] = inst[inst > 0]  # every part lies in one instance
    # per instance: its largest part keeps the id (ties: the lower part id)
    order = np.lexsort((parts, -part_size[parts], owner[parts]))
    first = np.r_[True, owner[parts][order][1:] != owner[parts][order][:-1]]
    new_of_part = np.zeros(s, np.int64)
    split = parts[order][~first]
    split = split[(part_size[split] > 0)
                  & (part_size[split] >= min_share * inst_size[owner[split]])]
    split = np.sort(split)
    new_of_part[split] = np.arange(cls.shape[0], cls.shape[0] + split.size)
    moved = (inst > 0) & (new_of_part[part] > 0)
    inst[moved] = new_of_part[part[moved]]
    cls = np.concatenate([cls, cls[owner[split]]])
    return inst, cls, np.concatenate([parent, owner[split]]), int(split.size)
