"""The vote graph on superpoints: per-frame overlaps, +1/-1 edge votes, clusters = 3D instances.

Axis names: S nodes (superfaces), F frames, Q thing masks of all frames together (mask q is
per-frame id `mask_local[q]` of frame `mask_frame[q]`).

Overlap U_iq = share of node i's projected area in frame f(q) inside mask q, with the area
counted in pixels of the coverage render (association/visibility.py), so occlusion and the
image border are accounted for. Votes, after the paper, with choices of ours where it is
silent or where the simulated Grounded-SAM errors showed the literal rule failing:
- mask q's centre is argmax_i U_iq (ties: more pixels, then lower node id); every other node
  with U_iq > `overlap_threshold` (a member) gives +1 to its edge with the centre;
- nodes of the frame outside the mask give -1 to their edges with its members. Ours: the
  in-mask side is the members, not every node with U > 0, and "outside" is
  U_iq <= `outside_max_overlap` (paper: U = 0): with masks that bleed a few pixels over
  their borders, the literal rule makes a neighbour's touching superfaces part of the mask
  (no -1 between two adjacent objects) and cancels the +1s of a superface a neighbour's mask
  grazes; nodes whose pixels are mostly unknown (semantic 0, no instance: unprompted or
  missed) abstain, since "no label" is no evidence of another object. Stuff pixels vote.
Only thing masks vote; stuff is one segment and has no instances. The -1 votes are counted
only on node pairs that received a +1 (others can never be kept), as sparse row products,
never as the dense outer product of a mask's nodes with the frame's nodes.
Kept edges: total > 0 (paper) and at least `min_edge_votes` +1s (ours: one frame's mask that
spills onto a neighbour is not evidence). Connected components of the kept edges among the
thing nodes (member of a mask in at least `min_member_ratio` of the frames that see and label
them) are the 3D instances.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from panrecon_jax.association import visibility
from panrecon_jax.streaming import threaded_map
from panrecon_jax.perception.labels import FrameLabels


@dataclasses.dataclass
class Observations:
    """What every frame saw of the nodes, from the coverage renders (see module docstring)."""

    num_nodes: int
    num_frames: int
    mask_frame: np.ndarray  # int64 [Q] frame of each thing mask
    mask_local: np.ndarray  # int64 [Q] its per-frame instance id (1..M)
    mask_class: np.ndarray  # int64 [Q] its class id
    mask_score: np.ndarray  # float64 [Q] its detection score
    hit_mask: np.ndarray  # int64 [R] mask q of each (mask, node) overlap
    hit_node: np.ndarray  # int64 [R] node i
    hit_count: np.ndarray  # int64 [R] pixels of node i inside mask q (> 0)
    vis_frame: np.ndarray  # int64 [P] frame of each (frame, node) visibility
    vis_node: np.ndarray  # int64 [P] node i (covers >= 1 pixel)
    vis_area: np.ndarray  # int64 [P] pixels node i covers in the frame
    vis_labelled: np.ndarray  # int64 [P] of them, pixels with a semantic or instance label
    node_semantic: np.ndarray  # int64 [S, C + 1] pixels of each node with each semantic id


@dataclasses.dataclass
class Votes:
    """Summed edge votes on the node pairs that got a +1, and per-node membership counts."""

    edge_a: np.ndarray  # int64 [E] node a < b
    edge_b: np.ndarray  # int64 [E]
    positive: np.ndarray  # int64 [E] +1 votes
    negative: np.ndarray  # int64 [E] -1 votes (as a positive count)
    member_count: np.ndarray  # int64 [S] masks in which the node is a member (U > threshold)
    labelled_count: np.ndarray  # int64 [S] frames where the node is seen and mostly labelled
    # the evidence behind them, for clustering at the level of node groups (agglomerate):
    member: sp.csr_matrix | None = None  # [S, Q] node is a member of mask q
    labelled: sp.csr_matrix | None = None  # [S, F] node is seen and mostly labelled in frame f
    touch: sp.csr_matrix | None = None  # [S, Q] node overlaps mask q (U > outside) there
    mask_frame: np.ndarray | None = None  # int64 [Q] frame of each mask


def thing_masks(labels: FrameLabels, thing: np.ndarray) -> np.ndarray:
    """Per-frame ids int64 [m] (>= 1) of the instances whose class is a thing class."""
    cls = labels.instance_class
    if cls.size and (cls.min() < 0 or cls.max() >= thing.shape[0]):
        raise ValueError(f"instance_class has ids outside 0..{thing.shape[0] - 1} of the "
                         "class registry")
    ids = np.arange(cls.shape[0])
    return ids[(ids > 0) & thing[cls]]


def observe(segment: np.ndarray, vertices: np.ndarray, spacing: np.ndarray,
            K: np.ndarray, c2w: np.ndarray, depth, labels: Sequence[FrameLabels],
            thing: np.ndarray, *, tol: float, stride: int = 1,
            rendered_depth=None, mask_band_cells: float = 0.0,
            band_thin_ratio: float | None = None) -> Observations:
    """Render the superfaces into every frame and count them against its masks and labels.

    segment: int [V] node of each vertex; vertices: float64 [V, 3] m; spacing: float [V] m;
    K [F, 3, 3]; c2w [F, 4, 4]; depth [F, H, W] m (array or lazy stack); thing: bool [C + 1].
    mask_band_cells > 0: each thing mask also holds the unmasked pixels within that many mesh
    cells (the median vertex spacing) of it, projected at the pixel's depth
    (visibility.grow_masks): a thin thing's reconstruction is wider than its mask;
    band_thin_ratio: only masks thinner than that many band radii grow (None: all).
    """
    cell = float(np.median(spacing)) if len(spacing) else 0.0
    segment = np.asarray(segment, np.int64)
    s = int(segment.max()) + 1 if segment.size else 0
    c1 = thing.shape[0]
    n_frames = len(labels)
    cols = visibility.columns(vertices)

    def frame(f: int) -> tuple:
        """(masks [Q, 3], scores [Q], vis [N, 4], hits [M, 3] with frame-local mask indices,
        node_semantic [S, C + 1]) of frame f."""
        lab = labels[f]
        d = visibility.merged_depth(depth[f], None if rendered_depth is None
                                    else rendered_depth[f])
        if d.shape != lab.instance.shape:
            raise ValueError(f"frame {f}: labels {lab.instance.shape} and depth {d.shape} "
                             "must have the same [H, W]")
        d = d[::stride, ::stride]
        Ks = visibility.scaled_intrinsics(K[f], stride)
        idx, pix, z = visibility.seen_vertices(cols, Ks, c2w[f], d, tol=tol)
        render = visibility.coverage_render(segment[idx], pix, z, spacing[idx],
                                            float(Ks[0, 0]), d, tol=tol).reshape(-1)
        inst = lab.instance[::stride, ::stride].reshape(-1).astype(np.int64)
        sem = lab.semantic[::stride, ::stride].reshape(-1).astype(np.int64)
        if sem.size and sem.max() >= c1:
            raise ValueError(f"frame {f}: semantic id {int(sem.max())} outside the registry "
                             f"(0..{c1 - 1})")
        ids = thing_masks(lab, thing)
        m1 = lab.num_instances + 1
        to_q = np.zeros(m1, np.int64)  # per-frame id -> 1 + local mask index (0 = no mask)
        to_q[ids] = np.arange(1, ids.size + 1)
        masks = np.stack([np.full(ids.size, f), ids, lab.instance_class[ids]], 1)
        cov = render >= 0
        node = render[cov]
        mask_of_px = to_q[inst]  # 1 + local mask index of each pixel (0 = no mask)
        if mask_band_cells > 0:
            mask_of_px = visibility.grow_masks(
                mask_of_px.reshape(d.shape), d, mask_band_cells * cell, float(Ks[0, 0]),
                thin_ratio=band_thin_ratio).reshape(-1)
        mq = mask_of_px[cov]
        area = np.bincount(node, minlength=s)
        labelled = np.bincount(node, weights=(sem[cov] > 0) | (inst[cov] > 0), minlength=s)
        seen_nodes = np.flatnonzero(area)
        vis = np.stack([np.full(seen_nodes.size, f), seen_nodes, area[seen_nodes],
                        labelled[seen_nodes].astype(np.int64)], 1)
        key = np.bincount(node * (ids.size + 1) + mq, minlength=s * (ids.size + 1))
        nz = np.flatnonzero(key)
        nz = nz[nz % (ids.size + 1) > 0]
        hits = np.stack([nz % (ids.size + 1) - 1, nz // (ids.size + 1), key[nz]], 1)
        node_sem = np.bincount(node * c1 + sem[cov], minlength=s * c1).reshape(s, c1)
        return masks, lab.instance_score[ids], vis, hits, node_sem

    masks, scores, vis, hits = [], [], [], []
    node_semantic = np.zeros((s, c1), np.int64)
    q0 = 0
    for m, score_f, vis_f, hits_f, node_sem in threaded_map(frame, n_frames):  # frame order
        masks.append(m)
        scores.append(score_f)
        vis.append(vis_f)
        hits.append(hits_f + np.array([q0, 0, 0]))  # frame-local -> global mask index
        node_semantic += node_sem
        q0 += len(m)
    masks = np.concatenate(masks) if masks else np.zeros((0, 3), np.int64)
    hits = np.concatenate(hits) if hits else np.zeros((0, 3), np.int64)
    vis = np.concatenate(vis) if vis else np.zeros((0, 4), np.int64)
    score = np.concatenate(scores).astype(np.float64) if n_frames else np.zeros(0)
    return Observations(
        num_nodes=s, num_frames=n_frames, mask_frame=masks[:, 0], mask_local=masks[:, 1],
        mask_class=masks[:, 2], mask_score=score, hit_mask=hits[:, 0], hit_node=hits[:, 1],
        hit_count=hits[:, 2], vis_frame=vis[:, 0], vis_node=vis[:, 1], vis_area=vis[:, 2],
        vis_labelled=vis[:, 3], node_semantic=node_semantic)


def _rowdot(x: sp.csr_matrix, y: sp.csr_matrix, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """int64 [E] dot products of rows x[a[e]] and y[b[e]] (sparse, no dense outer product)."""
    if a.size == 0:
        return np.zeros(0, np.int64)
    return np.asarray(x[a].multiply(y[b]).sum(axis=1)).reshape(-1).astype(np.int64)


def vote(obs: Observations, *, overlap_threshold: float, negative_min_labelled: float,
         outside_max_overlap: float = 0.0) -> Votes:
    """Sum the +1/-1 votes of every thing mask of every frame (see module docstring)."""
    s, q = obs.num_nodes, obs.mask_frame.shape[0]
    vkey = obs.vis_frame * s + obs.vis_node
    order = np.argsort(vkey)
    pos_in = np.searchsorted(vkey[order], obs.mask_frame[obs.hit_mask] * s + obs.hit_node)
    area = obs.vis_area[order][pos_in]
    lab_ok = obs.vis_labelled >= negative_min_labelled * obs.vis_area
    u = obs.hit_count / np.maximum(area, 1)
    member = u > overlap_threshold

    # Centre of each mask: argmax U, then more pixels, then the lower node id.
    srt = np.lexsort((-obs.hit_node, obs.hit_count, u, obs.hit_mask))
    last = np.r_[obs.hit_mask[srt][1:] != obs.hit_mask[srt][:-1], True] if len(srt) else np.zeros(0, bool)
    centre = np.full(q, -1, np.int64)
    centre[obs.hit_mask[srt][last]] = obs.hit_node[srt][last]

    k = member & (obs.hit_node != centre[obs.hit_mask])
    pa = np.minimum(obs.hit_node[k], centre[obs.hit_mask[k]])
    pb = np.maximum(obs.hit_node[k], centre[obs.hit_mask[k]])
    pkey, positive = np.unique(pa * s + pb, return_counts=True)
    ea, eb = pkey // s, pkey % s

    f = obs.num_frames
    ones = lambda n: np.ones(n, np.int64)  # noqa: E731
    mem = sp.csr_matrix((ones(int(member.sum())), (obs.hit_node[member], obs.hit_mask[member])),
                        shape=(s, q))
    lab = sp.csr_matrix((ones(int(lab_ok.sum())), (obs.vis_node[lab_ok], obs.vis_frame[lab_ok])),
                        shape=(s, f))
    mask_to_frame = sp.csr_matrix((ones(q), (np.arange(q), obs.mask_frame)), shape=(q, f))
    mem_f = (mem @ mask_to_frame).tocsr()  # [S, F] member masks per frame
    # Z o Lab: node overlaps mask q (U > outside_max_overlap) and is labelled-visible there.
    hit_lab = lab_ok[order][pos_in] & (u > outside_max_overlap)
    touch_lab = sp.csr_matrix((ones(int(hit_lab.sum())),
                               (obs.hit_node[hit_lab], obs.hit_mask[hit_lab])), shape=(s, q))
    # -1 count of (a, b): masks where one is a member and the other labelled-visible outside it.
    negative = (_rowdot(mem_f, lab, ea, eb) - _rowdot(mem, touch_lab, ea, eb)
                + _rowdot(mem_f, lab, eb, ea) - _rowdot(mem, touch_lab, eb, ea))
    return Votes(edge_a=ea, edge_b=eb, positive=positive.astype(np.int64), negative=negative,
                 member_count=np.bincount(obs.hit_node[member], minlength=s),
                 labelled_count=np.bincount(obs.vis_node[lab_ok], minlength=s),
                 member=mem, labelled=lab, touch=touch_lab, mask_frame=obs.mask_frame)


def cluster(votes: Votes, num_nodes: int, *, min_member_ratio: float,
            min_instance_nodes: int, min_edge_votes: int = 1) -> np.ndarray:
    """3D instance int64 [S] of every node (0 = stuff / unlabelled, 1..N by decreasing size).

    Thing nodes are members of a mask in at least `min_member_ratio` of the frames that see and
    label them; instances are the connected components of the edges among them whose total
    is positive and that got at least `min_edge_votes` +1s (one frame is no evidence).
    """
    s = int(num_nodes)
    thing = thing_nodes(votes, min_member_ratio=min_member_ratio)
    keep = ((votes.positive > votes.negative) & (votes.positive >= min_edge_votes)
            & thing[votes.edge_a] & thing[votes.edge_b])
    g = sp.coo_matrix((np.ones(int(keep.sum())), (votes.edge_a[keep], votes.edge_b[keep])),
                      shape=(s, s))
    _, comp = csgraph.connected_components(g, directed=False)
    return compact_labels(np.where(thing, comp, -1), min_size=min_instance_nodes)


CLUSTERINGS = ("components", "agglomerative")


def thing_nodes(votes: Votes, *, min_member_ratio: float) -> np.ndarray:
    """bool [S]: members of a mask in >= min_member_ratio of the frames that see and label them."""
    return (votes.member_count > 0) & (
        votes.member_count >= min_member_ratio * np.maximum(votes.labelled_count, 1))


def agglomerate(votes: Votes, num_nodes: int, *, min_member_ratio: float,
                min_instance_nodes: int, min_edge_votes: int = 1,
                max_rounds: int = 1000) -> np.ndarray:
    """3D instance int64 [S] like `cluster`, by merging groups of nodes on mask-level votes.

    Connected components are single linkage: one superface that straddles two touching
    objects (their fronts are coplanar, so the normals cannot split them) carries positive
    edges to both and fuses them. Here every thing mask votes once on every pair of node
    groups: +1 if both have a member in it, -1 if one has and the other is seen and
    labelled in that frame without touching the mask. Each round merges the mutually best
    pairs (score > 0 and at least min_edge_votes +1s) among groups joined by a kept node
    edge, then re-counts the votes of the merged groups, so a straddler that joins one side
    brings that side's -1s from the other object's masks along.
    """
    if votes.member is None or votes.labelled is None or votes.touch is None:
        raise ValueError("agglomerate needs the Votes of graph.vote (with member, labelled "
                         "and touch matrices)")
    s = int(num_nodes)
    thing = thing_nodes(votes, min_member_ratio=min_member_ratio)
    keep = ((votes.positive > votes.negative) & (votes.positive >= min_edge_votes)
            & thing[votes.edge_a] & thing[votes.edge_b])
    ea, eb = votes.edge_a[keep], votes.edge_b[keep]
    group = np.arange(s)
    frames = votes.labelled.shape[1]
    mask_to_frame = sp.csr_matrix((np.ones(votes.mask_frame.size), (
        np.arange(votes.mask_frame.size), votes.mask_frame)), shape=(votes.mask_frame.size, frames))
    for _ in range(max_rounds):
        ga, gb = group[ea], group[eb]
        cand = ga != gb
        if not cand.any():
            break
        pair = np.unique(np.stack([np.minimum(ga[cand], gb[cand]),
                                   np.maximum(ga[cand], gb[cand])], 1), axis=0)
        assign = sp.csr_matrix((np.ones(s), (np.arange(s), group)), shape=(s, s))
        mem = ((assign.T @ votes.member) > 0).astype(np.int64).tocsr()  # [G, Q] any member
        lab = ((assign.T @ votes.labelled) > 0).astype(np.int64).tocsr()  # [G, F]
        tch = ((assign.T @ votes.touch) > 0).astype(np.int64).tocsr()  # [G, Q]
        mem_f = (mem @ mask_to_frame).tocsr()  # [G, F] masks with a member, per frame
        a, b = pair[:, 0], pair[:, 1]
        pos = _rowdot(mem, mem, a, b)
        neg = (_rowdot(mem_f, lab, a, b) - _rowdot(mem, tch, a, b)
               + _rowdot(mem_f, lab, b, a) - _rowdot(mem, tch, b, a))
        score = (pos - neg).astype(np.float64)
        ok = (score > 0) & (pos >= min_edge_votes)
        if not ok.any():
            break
        a, b, score = a[ok], b[ok], score[ok]
        # each group's best partner (ties: the lower partner id), merged when mutual
        both = np.concatenate([a, b])
        other = np.concatenate([b, a])
        sc = np.concatenate([score, score])
        order = np.lexsort((other, -sc, both))
        first = np.r_[True, both[order][1:] != both[order][:-1]]
        best = np.full(s, -1, np.int64)
        best[both[order][first]] = other[order][first]
        mutual = best[a] == b
        mutual &= best[b] == a
        if not mutual.any():
            break
        group = np.where(np.isin(group, b[mutual]),
                         _merge_target(s, b[mutual], a[mutual])[group], group)
    else:
        warnings.warn(f"association: agglomeration stopped after max_rounds={max_rounds} "
                      "rounds with merges left; instances may be split", stacklevel=2)
    return compact_labels(np.where(thing, group, -1), min_size=min_instance_nodes)


def _merge_target(s: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """int64 [s]: group id -> the id it merges into (disjoint pairs src -> dst; else itself)."""
    out = np.arange(s)
    out[src] = dst
    return out


def compact_labels(label: np.ndarray, *, min_size: int = 1,
                   weight: np.ndarray | None = None) -> np.ndarray:
    """Renumber labels int [n] (< 0 = none) to 1..N by decreasing size (0 = none).

    Groups with fewer than `min_size` members become 0; `weight` float [n] sizes members
    (default 1); ties go to the group whose first member comes first.
    """
    label = np.asarray(label, np.int64)
    out = np.zeros(label.shape[0], np.int64)
    ok = label >= 0
    if not ok.any():
        return out
    uniq, first, inv = np.unique(label[ok], return_index=True, return_inverse=True)
    count = np.bincount(inv.reshape(-1), minlength=uniq.size)
    size = count if weight is None else np.bincount(inv.reshape(-1), weights=weight[ok],
                                                     minlength=uniq.size)
    rank = np.lexsort((first, -size))
    new = np.zeros(uniq.size, np.int64)
    big = count[rank] >= min_size
    new[rank[big]] = np.arange(1, int(big.sum()) + 1)
    out[ok] = new[inv.reshape(-1)]
    return out
