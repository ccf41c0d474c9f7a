"""2D/3D id association by IoU, the class vote of each 3D instance and the 2D label rewrite.

Axis names as in association/graph.py (Q thing masks of all frames, N 3D instances). The
IoU of 3D instance n and mask q is counted in pixels of q's frame that the coverage render
covers (pixels the mesh does not reach, e.g. sky or depth holes, are in neither), which is
what the per-(mask, node) overlap counts give without a second pass over the images.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from panrecon_jax.association.graph import Observations
from panrecon_jax.streaming import LazySequence
from panrecon_jax.perception.labels import FrameLabels


def instance_mask_iou(obs: Observations, node_instance: np.ndarray):
    """Candidate pairs: mask q int64 [P], 3D instance n int64 [P] (>= 1) and their IoU [P]."""
    node_instance = np.asarray(node_instance, np.int64)
    n1 = int(node_instance.max()) + 1 if node_instance.size else 1
    q = obs.mask_frame.shape[0]
    mask_area = np.bincount(obs.hit_mask, weights=obs.hit_count, minlength=q)
    inst = node_instance[obs.hit_node]
    sel = inst > 0
    key, inv = np.unique(obs.hit_mask[sel] * n1 + inst[sel], return_inverse=True)
    inter = np.bincount(inv.reshape(-1), weights=obs.hit_count[sel], minlength=key.size)
    pq, pn = key // n1, key % n1
    vinst = node_instance[obs.vis_node]
    vsel = vinst > 0
    fkey, finv = np.unique(obs.vis_frame[vsel] * n1 + vinst[vsel], return_inverse=True)
    farea = np.bincount(finv.reshape(-1), weights=obs.vis_area[vsel], minlength=fkey.size)
    proj = farea[np.searchsorted(fkey, obs.mask_frame[pq] * n1 + pn)]
    iou = inter / np.maximum(mask_area[pq] + proj - inter, 1.0)
    return pq, pn, iou


def assign_per_frame(frame: np.ndarray, row: np.ndarray, col: np.ndarray, iou: np.ndarray,
                     *, min_iou: float) -> np.ndarray:
    """One-to-one matches per frame (Hungarian on IoU): bool [P] of the candidate pairs kept.

    frame, row, col: int [P] frame, row id (e.g. mask) and column id (e.g. instance) of each
    candidate pair with its iou [P]; pairs below `min_iou` are never kept.
    """
    keep = np.zeros(frame.shape[0], bool)
    ok = np.flatnonzero(iou >= min_iou)
    if ok.size == 0:
        return keep
    ok = ok[np.argsort(frame[ok], kind="stable")]
    bounds = np.flatnonzero(np.r_[True, frame[ok][1:] != frame[ok][:-1], True])
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        sel = ok[lo:hi]
        ur, ri = np.unique(row[sel], return_inverse=True)
        uc, ci = np.unique(col[sel], return_inverse=True)
        if ur.size == sel.size and uc.size == sel.size:  # no conflict: every pair is a match
            keep[sel] = True
            continue
        m = np.zeros((ur.size, uc.size))
        m[ri.reshape(-1), ci.reshape(-1)] = iou[sel]
        r, c = linear_sum_assignment(m, maximize=True)
        pair = np.full((ur.size, uc.size), -1, np.int64)
        pair[ri.reshape(-1), ci.reshape(-1)] = sel
        chosen = pair[r, c]
        keep[chosen[chosen >= 0]] = True
    return keep


def match_masks(obs: Observations, node_instance: np.ndarray, *, match_iou: float) -> np.ndarray:
    """3D instance int64 [Q] matched to every mask (0 = unmatched: no instance supervision)."""
    pq, pn, iou = instance_mask_iou(obs, node_instance)
    keep = assign_per_frame(obs.mask_frame[pq], pq, pn, iou, min_iou=match_iou)
    out = np.zeros(obs.mask_frame.shape[0], np.int64)
    out[pq[keep]] = pn[keep]
    return out


def vote_nodes(obs: Observations, mask_instance: np.ndarray, *, min_share: float,
               stuff: np.ndarray | None = None) -> np.ndarray:
    """Instance int64 [S] of each node by the associated 2D ids its pixels carry (ours).

    A node takes the id covering most of its pixels over all frames, if that id covers at
    least `min_share` of its labelled pixels (else 0: stuff/unlabelled). With `stuff` (bool
    [C + 1], the stuff classes), the id must also cover at least as many of the node's pixels
    as the stuff classes do together: a wall superface that a lamp's mask grazes in a fifth of
    its views stays wall (docs/method.md, "Stuff competes in the node vote").
    """
    s = obs.num_nodes
    gid = mask_instance[obs.hit_mask]
    sel = gid > 0
    n1 = int(mask_instance.max(initial=0)) + 1
    key, inv = np.unique(obs.hit_node[sel] * n1 + gid[sel], return_inverse=True)
    count = np.bincount(inv.reshape(-1), weights=obs.hit_count[sel], minlength=key.size)
    node, ids = key // n1, key % n1
    srt = np.lexsort((-ids, count, node))
    last = np.r_[node[srt][1:] != node[srt][:-1], True] if len(srt) else np.zeros(0, bool)
    out = np.zeros(s, np.int64)
    labelled = np.bincount(obs.vis_node, weights=obs.vis_labelled, minlength=s)
    best_node, best_count = node[srt][last], count[srt][last]
    ok = best_count >= min_share * np.maximum(labelled[best_node], 1)
    if stuff is not None:
        stuff = np.asarray(stuff, bool)
        if stuff.shape != (obs.node_semantic.shape[1],):
            raise ValueError(f"stuff must be bool [{obs.node_semantic.shape[1]}] (C + 1 "
                             f"classes), got {stuff.shape}")
        stuff_px = obs.node_semantic[:, stuff & (np.arange(stuff.size) > 0)].sum(axis=1)
        ok &= best_count >= stuff_px[best_node]
    out[best_node[ok]] = ids[srt][last][ok]
    return out


def class_votes(mask_instance: np.ndarray, mask_class: np.ndarray, mask_score: np.ndarray,
                *, num_instances: int, num_classes: int) -> np.ndarray:
    """Score-weighted class votes float64 [N + 1, C + 1] of each instance's matched masks.

    mask_instance, mask_class: int [Q]; mask_score: float [Q]; num_classes counts void (C + 1).
    """
    n1, c1 = int(num_instances) + 1, int(num_classes)
    sel = mask_instance > 0
    w = np.maximum(np.asarray(mask_score, np.float64)[sel], 1e-3)  # a zero score still counts
    return np.bincount(mask_instance[sel] * c1 + mask_class[sel], weights=w,
                       minlength=n1 * c1).reshape(n1, c1)


def instance_classes(votes: np.ndarray) -> np.ndarray:
    """Class int64 [N + 1] of each instance: the winner of its votes [N + 1, C + 1] (0: none)."""
    cls = np.argmax(votes, axis=1)
    cls[votes.max(axis=1) <= 0] = 0
    cls[0] = 0
    return cls.astype(np.int64)


def decisive_votes(votes: np.ndarray, *, min_share: float) -> np.ndarray:
    """bool [N + 1]: instances whose winning class holds >= min_share of their votes.

    Only these rewrite their masks' classes (relabel_frames): where an instance's masks
    disagree, e.g. it merged a chair and a table, or perception calls one object two classes
    in turn, the vote is as likely to spread an error as to fix one, so each mask keeps its
    own class. min_share 0 = every instance (the paper).
    """
    if not 0.0 <= min_share <= 1.0:
        raise ValueError(f"config.association.class_vote_min_share must be in [0, 1], "
                         f"got {min_share}")
    total = votes.sum(axis=1)
    decisive = votes.max(axis=1) >= min_share * total
    decisive[0] = False
    return decisive & (total > 0)


def relabel_frames(labels: Sequence[FrameLabels], mask_frame: np.ndarray,
                   mask_local: np.ndarray, mask_instance: np.ndarray, mask_score: np.ndarray,
                   instance_class: np.ndarray, *, class_vote: bool = True,
                   decisive: np.ndarray | None = None
                   ) -> tuple[Sequence[FrameLabels], Sequence[np.ndarray]]:
    """Frames with global instance ids and corrected semantics, and their ignore masks.

    Matched masks take their 3D instance's id and class (class_vote=False: they keep
    perception's class, the paper's no-correction ablation; decisive: bool [N + 1], only
    these instances rewrite the class, the others' masks keep their own, None = all: see
    decisive_votes); unmatched thing masks keep their
    semantic label but lose the instance (id 0) and are flagged in the ignore mask bool [H, W]
    (True: no instance loss there). instance_class: int [N + 1] of the global ids.
    Both are lazy (streaming.LazySequence): a frame is rewritten when it is read, so a long
    scene's frames are never all in memory.
    """
    order = np.argsort(mask_frame, kind="stable")
    bounds = np.searchsorted(mask_frame[order], np.arange(len(labels) + 1))
    cls32 = instance_class.astype(np.int32)
    rewrite = np.ones(instance_class.shape[0], bool) if decisive is None else np.asarray(
        decisive, bool)
    rewrite = rewrite & class_vote

    def frame(f: int) -> tuple[FrameLabels, np.ndarray]:
        lab = labels[f]
        qs = order[bounds[f]:bounds[f + 1]]
        m1 = lab.num_instances + 1
        lut = np.zeros(m1, np.int64)
        lut[mask_local[qs]] = mask_instance[qs]
        thing = np.zeros(m1, bool)
        thing[mask_local[qs]] = True
        score = np.zeros(instance_class.shape[0], np.float32)
        hit = mask_instance[qs] > 0
        score[mask_instance[qs][hit]] = mask_score[qs][hit]
        inst = lut[lab.instance]
        sem = np.where((inst > 0) & rewrite[inst], instance_class[inst], lab.semantic)
        return (FrameLabels(semantic=sem.astype(np.uint16), instance=inst.astype(np.uint16),
                            instance_class=cls32, instance_score=score),
                thing[lab.instance] & (inst == 0))

    both = LazySequence(len(labels), frame)
    return both.map(lambda pair: pair[0]), both.map(lambda pair: pair[1])


def stuff_class(semantic_counts: np.ndarray, thing: np.ndarray) -> np.ndarray:
    """int64 [n] most frequent stuff class of each row of pixel counts [n, C + 1] (0 if none)."""
    counts = np.where(thing[None, :] | (np.arange(thing.shape[0]) == 0)[None, :], 0,
                      semantic_counts)
    best = np.argmax(counts, axis=1)
    return np.where(counts.max(axis=1) > 0, best, 0).astype(np.int64)
