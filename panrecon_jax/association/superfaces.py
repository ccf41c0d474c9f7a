"""Superfaces: Felzenszwalb-Huttenlocher segmentation of the mesh graph on vertex normals.

The graph's nodes are mesh vertices, its edges the mesh edges, weighted like ScanNet's
segmentator: w = 1 - n_a . n_b, squared on convex edges (they matter less than concave ones,
where objects meet the floor or a wall). Segments are merged in order of increasing weight
while w <= Int(C) + k / |C| for both sides (FH 2004, eq. 5), then segments smaller than
`min_size` vertices are merged along the lightest edges. Each segment is a superface; the mean
of its vertices is its superpoint, a node of the association graph (association/graph.py).

The union-find runs as a Python loop over the sorted edges (FH is sequential by nature), on
plain lists; edges of weight 0 (coplanar vertices, common on synthetic meshes) are always
merged first by FH, so they are pre-merged with scipy's connected components, which gives the
same result and leaves the loop only the edges that can be refused.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph


def mesh_edges(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Unique undirected edges int64 [E, 2] (a < b) of triangle faces int [F, 3]."""
    faces = np.asarray(faces, np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be [F, 3] vertex indices, got shape {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        raise ValueError(f"faces index vertices outside 0..{num_vertices - 1}")
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    key = np.sort(e[:, 0] * num_vertices + e[:, 1])  # sort + diff: faster than np.unique here
    key = key[np.r_[True, key[1:] != key[:-1]]]
    return np.stack([key // num_vertices, key % num_vertices], axis=1)


def edge_weights(vertices: np.ndarray, normals: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """float64 [E] ScanNet segmentator weights: 1 - n_a.n_b, squared where the edge is convex.

    vertices: float [V, 3] m; normals: float [V, 3] unit outward; edges: int [E, 2].
    """
    a, b = edges[:, 0], edges[:, 1]
    na, nb = normals[a], normals[b]
    w = np.clip(1.0 - np.einsum("ij,ij->i", na, nb), 0.0, 2.0)
    # ScanNet's test: the edge is convex where n_b . (p_b - p_a) > 0.
    convex = np.einsum("ij,ij->i", nb, vertices[b] - vertices[a]) > 0
    return np.where(convex, w * w, w)


def mask_cut_fraction(vertices: np.ndarray, edges: np.ndarray, K: np.ndarray, c2w: np.ndarray,
                      depth, instances, *, tol: float, stride: int = 1,
                      rendered_depth=None) -> np.ndarray:
    """float64 [E]: the share of frames whose masks put an edge's two ends in different masks.

    Counted over the frames that see both ends (visibility.seen_vertices) with at least one
    end inside a mask: ends in two masks, or in a mask and in none, cut the edge; ends in one
    mask keep it whole. Edges no such frame saw get 0. Normals cannot split the coplanar
    fronts of two touching cabinets; the masks of the frames that see them apart can.
    vertices float64 [V, 3] m; edges int [E, 2]; K [F, 3, 3]; c2w [F, 4, 4]; depth [F, H, W] m;
    instances: per-frame instance maps int [H, W] (0 = no mask).
    """
    from panrecon_jax.association import visibility

    a, b = edges[:, 0], edges[:, 1]
    cut = np.zeros(edges.shape[0], np.int64)
    total = np.zeros(edges.shape[0], np.int64)
    cols = visibility.columns(vertices)
    for f in range(len(instances)):
        d = visibility.merged_depth(depth[f], None if rendered_depth is None
                                    else rendered_depth[f])[::stride, ::stride]
        idx, pix, _ = visibility.seen_vertices(cols, visibility.scaled_intrinsics(K[f], stride),
                                               c2w[f], d, tol=tol)
        inst = np.full(vertices.shape[0], -1, np.int64)
        inst[idx] = np.asarray(instances[f])[::stride, ::stride].reshape(-1)[pix]
        ia, ib = inst[a], inst[b]
        counted = (ia >= 0) & (ib >= 0) & ((ia > 0) | (ib > 0))
        total += counted
        cut += counted & (ia != ib)
    return cut / np.maximum(total, 1)


def felzenszwalb_segments(num_vertices: int, edges: np.ndarray, weights: np.ndarray, *,
                          k: float, min_size: int) -> np.ndarray:
    """Segment id int64 [V] in 0..S-1 of every vertex (FH 2004 with a minimum segment size).

    edges: int [E, 2] vertex pairs; weights: float [E] >= 0; k: the FH threshold constant;
    min_size: segments with fewer vertices are merged into a neighbour along the lightest edge.
    """
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    weights = np.asarray(weights, np.float64).reshape(-1)
    if weights.shape[0] != edges.shape[0]:
        raise ValueError(f"weights [{weights.shape[0]}] must match edges [{edges.shape[0]}]")
    if k < 0 or min_size < 0:
        raise ValueError(f"fh_k ({k}) and fh_min_size ({min_size}) must be >= 0")
    n = int(num_vertices)
    zero = weights <= 0.0
    # FH merges every weight-0 edge it meets first (0 <= Int + k/|C| always): take them at once.
    g = sp.coo_matrix((np.ones(int(zero.sum())), (edges[zero, 0], edges[zero, 1])), shape=(n, n))
    n0, comp = csgraph.connected_components(g, directed=False)
    size_l = np.bincount(comp, minlength=n0).tolist()
    parent_l = list(range(n0))
    thresh_l = [k / s for s in size_l]  # Int(C) = 0 for the pre-merged components

    rest = ~zero
    ea, eb, w = comp[edges[rest, 0]], comp[edges[rest, 1]], weights[rest]
    keep = ea != eb
    order = np.argsort(w[keep], kind="stable")
    ea_l, eb_l, w_l = ea[keep][order].tolist(), eb[keep][order].tolist(), w[keep][order].tolist()

    def find(x: int) -> int:
        root = x
        while parent_l[root] != root:
            root = parent_l[root]
        while parent_l[x] != root:  # path compression
            parent_l[x], x = root, parent_l[x]
        return root

    for a, b, wt in zip(ea_l, eb_l, w_l):
        ra, rb = find(a), find(b)
        if ra == rb or wt > thresh_l[ra] or wt > thresh_l[rb]:
            continue
        if size_l[ra] < size_l[rb]:
            ra, rb = rb, ra
        parent_l[rb] = ra
        size_l[ra] += size_l[rb]
        thresh_l[ra] = wt + k / size_l[ra]  # edges arrive sorted, so wt is the new Int(C)

    if min_size > 1:
        for a, b in zip(ea_l, eb_l):
            ra, rb = find(a), find(b)
            if ra != rb and (size_l[ra] < min_size or size_l[rb] < min_size):
                if size_l[ra] < size_l[rb]:
                    ra, rb = rb, ra
                parent_l[rb] = ra
                size_l[ra] += size_l[rb]

    label_root = np.array([find(c) for c in range(n0)], np.int64)
    _, seg = np.unique(label_root[comp], return_inverse=True)
    return seg.reshape(-1).astype(np.int64)


def superpoints(vertices: np.ndarray, segment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres float64 [S, 3] (mean vertex, m) and vertex counts int64 [S] of the segments."""
    segment = np.asarray(segment, np.int64)
    s = int(segment.max()) + 1 if segment.size else 0
    count = np.bincount(segment, minlength=s)
    centre = np.stack([np.bincount(segment, weights=vertices[:, d], minlength=s)
                       for d in range(3)], axis=1) / np.maximum(count, 1)[:, None]
    return centre, count


def segment_mesh(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, *,
                 k: float, min_size: int) -> np.ndarray:
    """Superface id int64 [V] of every vertex of a mesh (vertices [V, 3] m, normals [V, 3])."""
    vertices = np.asarray(vertices, np.float64)
    normals = np.asarray(normals, np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or normals.shape != vertices.shape:
        raise ValueError(f"vertices {vertices.shape} and normals {normals.shape} must be [V, 3]")
    if not np.isfinite(normals).all():
        raise ValueError("vertex normals contain NaN/inf: recompute them on a clean mesh")
    edges = mesh_edges(faces, vertices.shape[0])
    w = edge_weights(vertices, normals, edges)
    return felzenszwalb_segments(vertices.shape[0], edges, w, k=k, min_size=min_size)
