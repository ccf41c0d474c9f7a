"""A floor faces up: stuff superfaces of an up-facing class that face sideways or down join a thing.

Why (docs/method.md, "Up-facing stuff"): the masks' persistent errors label the lower parts
of furniture (a seat's underside, the legs between it and the floor) with the floor around
them, so those superfaces vote floor and take no instance, although no floor can face
sideways or down. Such a superface takes the thing instance it shares the most mesh edges
with, a few rounds so a chain (a leg below a seat's underside) joins too; one with no thing
neighbour keeps its class. World up comes from the cameras (`data.camera.up_from_cameras`).
"""

from __future__ import annotations

import numpy as np


def up_facing_classes(classes, names: str) -> np.ndarray:
    """bool [C + 1] (void first): the classes of the ClassRegistry `classes` named in `names`
    (comma-separated, the config's `association.up_facing_stuff`); names not in the registry
    are ignored, so one default serves every class list (the association's stats list the
    classes it used)."""
    mask = np.zeros(classes.num_classes + 1, bool)
    mask[[classes.id_of(n.strip()) for n in str(names).split(",") if n.strip()]] = True
    mask[0] = False  # id_of gives 0 for a name not in the registry
    return mask


def node_up_cosine(segment: np.ndarray, normals: np.ndarray, up: np.ndarray,
                   num_nodes: int) -> np.ndarray:
    """float64 [S]: the mean over each node's vertices of normal . up (1 = faces up).

    segment int [V] node of each vertex; normals float [V, 3] unit vertex normals (outward:
    towards the free space the cameras saw); up float [3] unit world up."""
    cos = np.asarray(normals, np.float64) @ np.asarray(up, np.float64)
    count = np.bincount(segment, minlength=num_nodes)
    return np.bincount(segment, weights=cos, minlength=num_nodes) / np.maximum(count, 1)


def join_misoriented_stuff(node_instance: np.ndarray, node_class: np.ndarray,
                           instance_class: np.ndarray, segment: np.ndarray,
                           edges: np.ndarray, up_cosine: np.ndarray, up_facing: np.ndarray,
                           *, min_cosine: float, rounds: int):
    """(node_instance int64 [S], node_class int64 [S], joined int): the inputs with every
    node of instance 0 whose class is up-facing (`up_facing` bool [C + 1]) and whose
    `up_cosine` [S] is below `min_cosine` given the thing instance it shares the most mesh
    edges with (ties: the lower id), and that instance's class (`instance_class` [N + 1]),
    in up to `rounds` rounds (a node joins once a neighbour has an instance).

    segment int [V] node of each vertex; edges int [E, 2] mesh edges (vertex ids)."""
    inst = np.asarray(node_instance, np.int64).copy()
    cls = np.asarray(node_class, np.int64).copy()
    candidate = (inst == 0) & up_facing[cls] & (np.asarray(up_cosine) < min_cosine)
    a, b = segment[edges[:, 0]], segment[edges[:, 1]]
    cross = a != b
    src, dst = np.r_[a[cross], b[cross]], np.r_[b[cross], a[cross]]  # both directions
    n1 = int(inst.max(initial=0)) + 1
    joined = 0
    for _ in range(int(rounds)):
        take = candidate[src] & (inst[src] == 0) & (inst[dst] > 0)
        if not take.any():
            break
        key, count = np.unique(src[take] * n1 + inst[dst[take]], return_counts=True)
        node, ids = key // n1, key % n1
        order = np.lexsort((-ids, count, node))  # per node: most edges last, then lower id
        last = np.r_[node[order][1:] != node[order][:-1], True]
        node, ids = node[order][last], ids[order][last]
        inst[node], cls[node] = ids, instance_class[ids]
        joined += node.size
    return inst, cls, joined
