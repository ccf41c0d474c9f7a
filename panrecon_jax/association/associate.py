"""Instance association and label correction: `associate` runs the graph method or the tracker.

Graph method (paper; docs/method.md): superfaces (association/superfaces.py) -> coverage
renders counted against every frame's masks (graph.observe) -> vote graph and clusters
(graph.vote, graph.cluster) -> Hungarian 2D/3D matching by IoU (matching.match_masks) ->
class vote and label rewrite (matching) -> superfaces of an up-facing stuff class (a floor)
that face sideways or down join their thing neighbour (orientation) -> an instance's large
parts that its own surface does not connect take new ids (connectivity). 3D instances no
mask matches are dropped, and ids are renumbered 1..N by decreasing vertex count (before the
orientation and connectivity steps, which leave the frames' ids alone). The per-vertex output
(`node_output`): "vote" (default, ours) gives every superface the associated 2D id most of
its pixels carry over all frames (the graph decides the ids, the masks the extent: thin
parts that the clusters cut off, e.g. chair legs, come back), "clusters" the graph clusters
themselves. The tracking baseline (association/tracking.py) ends with the same kind of
vote, per vertex, so the two differ only in how they associate; so does the gt_boxes
REFERENCE (association/gt_boxes.py, reads ground truth). linear_assignment and contrastive
(association/linear_assignment.py) do no 3D association: they pass perception's per-frame
labels to stage 2. All return the
same `AssociationResult`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import numpy as np

from panrecon_jax.association import (connectivity, graph, gt_boxes, linear_assignment,
                                      matching, orientation, superfaces, tracking, visibility)
from panrecon_jax.data.camera import up_from_cameras
from panrecon_jax.streaming import LazySequence
from panrecon_jax.perception.labels import FrameLabels

METHODS = ("graph", "tracking", "linear_assignment", "contrastive", "gt_boxes")
PER_FRAME_METHODS = ("linear_assignment", "contrastive")  # stage 2 reads per-frame ids
NODE_OUTPUTS = ("vote", "clusters")


@dataclasses.dataclass
class AssociationResult:
    """3D instances of the mesh and the associated, corrected 2D labels of every frame."""

    method: str
    vertex_instance: np.ndarray  # int32 [V], 0 = none, 1..N global ids
    vertex_class: np.ndarray  # int32 [V], semantic id (0 = unknown)
    instance_class: np.ndarray  # int32 [N + 1], class of each global id (index 0 = 0)
    # per frame, lazy where it came from disk or was rewritten (streaming.LazySequence):
    associated: Sequence[FrameLabels]  # global ids, corrected semantics
    instance_ignore: Sequence[np.ndarray]  # bool [H, W]: dropped masks, no instance loss
    vertices: np.ndarray  # float64 [V, 3] m, the mesh the instances live on
    faces: np.ndarray  # int64 [F, 3]
    segment: np.ndarray | None = None  # int32 [V] superface of each vertex (graph method)
    superpoints: np.ndarray | None = None  # float64 [S, 3] m, superface centres
    node_instance: np.ndarray | None = None  # int32 [S]
    graph: dict[str, np.ndarray] | None = None  # edge_a, edge_b, positive, negative [E]
    stats: dict = dataclasses.field(default_factory=dict)
    # int32 [N + 1]: the id each id was split from (association/connectivity.py; itself for
    # the ids the frames carry, which come first); None = no split ids
    instance_parent: np.ndarray | None = None

    @property
    def num_instances(self) -> int:
        return int(self.instance_class.shape[0] - 1)


def _check_inputs(vertices, K, c2w, depth, labels, rendered_depth):
    n = len(labels)
    if np.shape(K) != (n, 3, 3):
        raise ValueError(f"K must be [{n}, 3, 3] (one per frame of labels), got {np.shape(K)}")
    if np.shape(c2w) != (n, 4, 4):
        raise ValueError(f"c2w must be [{n}, 4, 4], got {np.shape(c2w)}")
    if len(depth) != n:
        raise ValueError(f"depth has {len(depth)} frames, labels {n}")
    if rendered_depth is not None and len(rendered_depth) != n:
        raise ValueError(f"rendered_depth has {len(rendered_depth)} frames, labels {n}")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise ValueError(f"mesh vertices must be finite [V, 3], got {vertices.shape}")
    for f, lab in enumerate(labels if isinstance(labels, list) else ()):  # lazy: all read
        if not isinstance(lab, FrameLabels):  # as FrameLabels, not read twice to check
            raise TypeError(f"labels[{f}] is {type(lab).__name__}, expected FrameLabels")


def _finish(unit_instance, mask_instance, mask_frame, mask_local, mask_class, mask_score,
            weight, labels, thing, class_vote, class_vote_min_share):
    """Keep the ids some mask took, renumber them 1..N by decreasing size (`weight` [units]
    sums per id, ties by old id), vote their classes and rewrite the frames (only the
    instances whose vote is decisive: matching.decisive_votes)."""
    unit_instance = np.asarray(unit_instance, np.int64)
    n_old = int(max(unit_instance.max(initial=0), mask_instance.max(initial=0))) + 1
    size = np.bincount(unit_instance, weights=weight, minlength=n_old)
    keep = np.zeros(n_old, bool)
    keep[mask_instance[mask_instance > 0]] = True
    keep[0] = False
    old = np.flatnonzero(keep)
    old = old[np.lexsort((old, -size[old]))]
    old_to_new = np.zeros(n_old, np.int64)
    old_to_new[old] = np.arange(1, old.size + 1)
    inst, mask_new = old_to_new[unit_instance], old_to_new[mask_instance]
    votes = matching.class_votes(mask_new, mask_class, mask_score, num_instances=old.size,
                                 num_classes=thing.shape[0])
    cls = matching.instance_classes(votes)
    decisive = matching.decisive_votes(votes, min_share=class_vote_min_share)
    associated, ignore = matching.relabel_frames(labels, mask_frame, mask_local, mask_new,
                                                 mask_score, cls, class_vote=class_vote,
                                                 decisive=decisive)
    return inst, cls, associated, ignore


def _band_thin_ratio(config_assoc) -> float | None:
    """Masks thinner than this many band radii grow (mask_band_thin_only), else None: with
    a mesh one band wider than the thing, its overlap U = w / (w + band) of a mask of
    half-width w stays under overlap_threshold t exactly when w < band * t / (1 - t)."""
    if not bool(config_assoc.mask_band_thin_only):
        return None
    t = min(float(config_assoc.overlap_threshold), 0.99)
    return t / (1.0 - t)


def associate(mesh, K: np.ndarray, c2w: np.ndarray, depth, labels: Sequence[FrameLabels],
              classes, config_assoc, *, rendered_depth=None,
              gt_boxes_of: np.ndarray | None = None) -> AssociationResult:
    """Give every mesh vertex a 3D instance and class, and every frame global ids.

    mesh: trimesh.Trimesh in world metres; K float [N, 3, 3]; c2w float [N, 4, 4] OpenCV
    camera-to-world; depth float32 [N, H, W] m (0 = none; array or lazy stack); labels: N
    FrameLabels [H, W]; classes: ClassRegistry; config_assoc: config.association;
    rendered_depth: optional float32 [N, H, W] m used where depth has holes; gt_boxes_of:
    float [B, 2, 3] m, min / max corners of the GT things' boxes (gt_boxes reference only).
    """
    method = str(config_assoc.method)
    if method not in METHODS:
        raise ValueError(f"config.association.method must be one of {METHODS}, got {method!r}")
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    K = np.asarray(K, np.float64)
    c2w = np.asarray(c2w, np.float64)
    labels = labels if isinstance(labels, LazySequence) else list(labels)
    _check_inputs(vertices, K, c2w, depth, labels, rendered_depth)
    thing = np.asarray(classes.thing_mask(), bool)
    tol = float(config_assoc.visibility_tol_m)
    if str(config_assoc.node_output) not in NODE_OUTPUTS:
        raise ValueError(f"config.association.node_output must be one of {NODE_OUTPUTS}, "
                         f"got {config_assoc.node_output!r}")
    stride = int(config_assoc.pixel_stride)
    if stride < 1:
        raise ValueError(f"config.association.pixel_stride must be >= 1, got {stride}")
    stats: dict = {"method": method, "vertices": int(vertices.shape[0]), "frames": len(labels)}
    t0 = time.perf_counter()

    class_vote = bool(config_assoc.class_vote)
    vote_share = float(config_assoc.class_vote_min_share)
    if method in PER_FRAME_METHODS:
        associated, ignore, top = linear_assignment.per_frame_labels(labels, thing)
        stats.update(per_frame_masks=int(top), time_total_s=time.perf_counter() - t0)
        nv = vertices.shape[0]
        return AssociationResult(method, np.zeros(nv, np.int32), np.zeros(nv, np.int32),
                                 np.zeros(top + 1, np.int32), associated, ignore, vertices,
                                 faces, stats=stats)
    if method in ("tracking", "gt_boxes"):
        if method == "tracking":
            mf, ml, mc, ms, mi = tracking.track(K, c2w, depth, labels, thing, tol=tol,
                                                match_iou=float(config_assoc.match_iou),
                                                stride=stride, rendered_depth=rendered_depth)
        else:
            if gt_boxes_of is None:
                raise ValueError("config.association.method='gt_boxes' needs the scene's GT "
                                 "mesh with per-vertex instances (a synthetic or labelled scene)")
            mf, ml, mc, ms, mi = gt_boxes.assign_masks(
                K, c2w, depth, labels, thing, np.asarray(gt_boxes_of, np.float64),
                min_share=float(config_assoc.gt_box_min_share), stride=stride,
                rendered_depth=rendered_depth)
        stats["time_track_s"] = time.perf_counter() - t0
        vinst, sem_counts = tracking.vertex_votes(
            vertices, K, c2w, depth, labels, mf, ml, mi, tol=tol,
            min_member_ratio=float(config_assoc.min_member_ratio),
            num_classes=thing.shape[0], stride=stride, rendered_depth=rendered_depth)
        inst, cls, associated, ignore = _finish(vinst, mi, mf, ml, mc, ms, None, labels, thing,
                                                class_vote, vote_share)
        vclass = np.where(inst > 0, cls[inst], matching.stuff_class(sem_counts, thing))
        stats.update(masks=int(mf.size), tracks=int(mi.max(initial=0)),
                     instances=int(cls.shape[0] - 1), time_total_s=time.perf_counter() - t0)
        return AssociationResult(method, inst.astype(np.int32), vclass.astype(np.int32),
                                 cls.astype(np.int32), associated, ignore, vertices, faces,
                                 stats=stats)

    normals = np.asarray(mesh.vertex_normals, np.float64)
    edges = superfaces.mesh_edges(faces, vertices.shape[0])
    weights = superfaces.edge_weights(vertices, normals, edges)
    cut_weight = float(config_assoc.mask_cut_weight)
    if cut_weight > 0:
        instances = LazySequence(len(labels), lambda f: labels[f].instance)
        weights = weights + cut_weight * superfaces.mask_cut_fraction(
            vertices, edges, K, c2w, depth, instances, tol=tol, stride=stride,
            rendered_depth=rendered_depth)
    segment = superfaces.felzenszwalb_segments(vertices.shape[0], edges, weights,
                                               k=float(config_assoc.fh_k),
                                               min_size=int(config_assoc.fh_min_size))
    centres, seg_size = superfaces.superpoints(vertices, segment)
    spacing = visibility.vertex_spacing(vertices, edges)
    stats["time_superfaces_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    obs = graph.observe(segment, vertices, spacing, K, c2w, depth, labels, thing, tol=tol,
                        stride=stride, rendered_depth=rendered_depth,
                        mask_band_cells=float(config_assoc.mask_band_cells),
                        band_thin_ratio=_band_thin_ratio(config_assoc))
    stats["time_observe_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    votes = graph.vote(obs, overlap_threshold=float(config_assoc.overlap_threshold),
                       negative_min_labelled=float(config_assoc.negative_min_labelled),
                       outside_max_overlap=float(config_assoc.outside_max_overlap))
    clustering = str(config_assoc.clustering)
    if clustering not in graph.CLUSTERINGS:
        raise ValueError(f"config.association.clustering must be one of {graph.CLUSTERINGS}, "
                         f"got {clustering!r}")
    node_inst = (graph.agglomerate if clustering == "agglomerative" else graph.cluster)(
        votes, obs.num_nodes, min_member_ratio=float(config_assoc.min_member_ratio),
        min_instance_nodes=int(config_assoc.min_instance_nodes),
        min_edge_votes=int(config_assoc.min_edge_votes))
    mask_inst = matching.match_masks(obs, node_inst, match_iou=float(config_assoc.match_iou))
    stats["clusters"] = int(node_inst.max(initial=0))
    if config_assoc.node_output == "vote":
        node_inst = matching.vote_nodes(
            obs, mask_inst, min_share=float(config_assoc.vote_min_share),
            stuff=~thing if bool(config_assoc.vote_stuff_competes) else None)
    node_new, cls, associated, ignore = _finish(
        node_inst, mask_inst, obs.mask_frame, obs.mask_local, obs.mask_class,
        obs.mask_score, seg_size.astype(np.float64), labels, thing, class_vote, vote_share)
    node_class = np.where(node_new > 0, cls[node_new],
                          matching.stuff_class(obs.node_semantic, thing))
    up_facing = orientation.up_facing_classes(classes, config_assoc.up_facing_stuff)
    stats["up_facing_classes"] = [n for n, on in zip(classes.names, up_facing[1:]) if on]
    stats["misoriented_stuff_joined"] = 0
    if up_facing.any():
        try:
            up = up_from_cameras(c2w)
        except ValueError as e:
            raise ValueError(f"config.association.up_facing_stuff needs the world's up from the "
                             f"cameras ({e}); set it to '' to skip the step") from None
        up_cos = orientation.node_up_cosine(segment, normals, up, obs.num_nodes)
        node_new, node_class, stats["misoriented_stuff_joined"] = \
            orientation.join_misoriented_stuff(
                node_new, node_class, cls, segment, edges, up_cos, up_facing,
                min_cosine=float(config_assoc.up_facing_min_cosine),
                rounds=int(config_assoc.up_facing_rounds))
    node_new, cls, parent, stats["parts_split_off"] = connectivity.split_disconnected(
        node_new, cls, segment, edges, vertices,
        min_share=float(config_assoc.split_min_share))
    stats["time_graph_match_s"] = time.perf_counter() - t1
    stats.update(superfaces=int(obs.num_nodes), masks=int(obs.mask_frame.size),
                 edges_voted=int(votes.edge_a.size),
                 edges_kept=int(((votes.positive > votes.negative)
                                    & (votes.positive >= int(config_assoc.min_edge_votes))).sum()),
                 instances=int(cls.shape[0] - 1),
                 masks_matched=int((mask_inst > 0).sum()),
                 time_total_s=time.perf_counter() - t0)
    g = dict(edge_a=votes.edge_a.astype(np.int32), edge_b=votes.edge_b.astype(np.int32),
             positive=votes.positive.astype(np.int32), negative=votes.negative.astype(np.int32))
    return AssociationResult(
        method, node_new[segment].astype(np.int32), node_class[segment].astype(np.int32),
        cls.astype(np.int32), associated, ignore, vertices, faces,
        segment=segment.astype(np.int32), superpoints=centres,
        node_instance=node_new.astype(np.int32), graph=g, stats=stats,
        instance_parent=parent.astype(np.int32))
