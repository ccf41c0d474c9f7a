"""Per-vertex 3D label metrics of a labelled predicted mesh against a labelled GT mesh.

Labels are transferred by nearest vertex (scipy cKDTree), in two directions:
- pred -> GT (the headline numbers, `mesh_*`): every GT vertex takes the labels of the
  nearest predicted vertex, so all of the GT surface is scored (missing geometry is
  scored by whatever is nearest, or as a miss beyond `max_dist_m`);
- GT -> pred (`*_on_pred`): every predicted vertex takes the GT labels of the nearest GT
  vertex, i.e. the labelled mesh as a user sees it (hallucinated geometry is scored too).
Semantic: mIoU/mAcc over classes present in GT; instance: mCov/mWCov over GT thing
instances; panoptic: PQ on vertices (a segment is a (class, id) pair over the mesh).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from panrecon_jax.evaluation.instance import coverage
from panrecon_jax.evaluation.mesh import observed_mask
from panrecon_jax.evaluation.panoptic import panoptic_quality
from panrecon_jax.evaluation.semantic import confusion, miou_macc
from panrecon_jax.streaming import thread_count


def _gt_labels(gt_mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    attrs = getattr(gt_mesh, "vertex_attributes", {}) or {}
    missing = [k for k in ("semantic", "instance") if k not in attrs]
    if missing:
        raise ValueError(f"gt_mesh: vertex_attributes lacks {missing} (need per-vertex "
                         "'semantic' and 'instance')")
    sem = np.asarray(attrs["semantic"]).reshape(-1).astype(np.int64)
    inst = np.asarray(attrs["instance"]).reshape(-1).astype(np.int64)
    if len(sem) != len(gt_mesh.vertices) or len(inst) != len(gt_mesh.vertices):
        raise ValueError(f"gt_mesh: 'semantic' {sem.shape} and 'instance' {inst.shape} must "
                         f"have one entry per vertex ({len(gt_mesh.vertices)})")
    return sem, inst


def _facing_normals(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """float64 [V, 3] for observed_mask's facing test: vertex normals on the vertices marked
    one-sided, zero rows (either side) elsewhere; None when the mesh marks no vertex."""
    attrs = getattr(mesh, "vertex_attributes", {}) or {}
    if "one_sided" not in attrs or len(mesh.faces) == 0:
        return None
    one_sided = np.asarray(attrs["one_sided"]).reshape(-1) != 0
    return np.where(one_sided[:, None], np.asarray(mesh.vertex_normals, np.float64), 0.0)


def observed_part(gt_mesh: trimesh.Trimesh, *, K: np.ndarray, c2w: np.ndarray, depth,
                  margin_m: float = 0.05) -> trimesh.Trimesh:
    """The labelled GT vertices some frame saw from their front (a vertex-only mesh with the
    same attributes).

    Culled like the geometric metrics (evaluation.mesh.observed_mask), and by facing where
    the mesh says its faces are one-sided: a synthetic GT mesh also has surfaces no frame
    observed (undersides, backs against walls) that no method could label, and those lying
    on another surface (a chair leg's bottom on the floor) pass the depth test, so a vertex
    of vertex_attributes 'one_sided' != 0 also needs its normal towards the camera (the
    synthetic meshes mark their solids so; their quads are seen from both sides). Real GT
    meshes (ScanNet) are scans, so they hold observed surfaces only and carry no such mark.
    K [N, 3, 3], c2w [N, 4, 4]; depth float [N, H, W] m or a callable frame -> [H, W].
    """
    sem, inst = _gt_labels(gt_mesh)
    seen = observed_mask(np.asarray(gt_mesh.vertices), K=K, c2w=c2w, depth=depth,
                         margin_m=margin_m, normals=_facing_normals(gt_mesh),
                         workers=thread_count())
    out = trimesh.Trimesh(np.asarray(gt_mesh.vertices)[seen], np.zeros((0, 3), np.int64),
                          process=False)
    out.vertex_attributes = {"semantic": sem[seen], "instance": inst[seen]}
    return out


def observed_gt_in_run_ids(scene, registry, *, margin_m: float = 0.05) -> trimesh.Trimesh:
    """observed_part of scene.gt_mesh with semantic ids of `registry` (the prompt's class list;
    unprompted classes -> 0) and instance ids on thing classes only."""
    g = scene.gt_mesh
    sem = registry.remap_table(scene.classes)[np.asarray(g.vertex_attributes["semantic"], np.int64)]
    inst = np.asarray(g.vertex_attributes["instance"], np.int64)
    gt = trimesh.Trimesh(np.asarray(g.vertices), np.asarray(g.faces), process=False)
    gt.vertex_attributes = {**g.vertex_attributes, "semantic": sem,
                            "instance": np.where(registry.thing_mask()[sem], inst, 0)}
    return observed_part(gt, K=scene.K, c2w=scene.eval_c2w, depth=scene.eval_depth,
                         margin_m=margin_m)  # exact poses / depth: GT side


def _scores(pred_sem, pred_inst, gt_sem, gt_inst, *, num_classes, thing, protocol):
    sem = miou_macc(confusion(pred_sem, gt_sem, num_classes))
    cov = coverage(pred_inst, gt_inst)  # standard: over all vertices (docs/metrics.md)
    pq = panoptic_quality(pred_sem, pred_inst, gt_sem, gt_inst, thing_mask=thing,
                          protocol=protocol)
    return dict(miou=sem["miou"], macc=sem["macc"], mcov=cov["mcov"], mwcov=cov["mwcov"],
                pq=pq["pq"], sq=pq["sq"], rq=pq["rq"])


def mesh_label_metrics(pred_mesh: trimesh.Trimesh, pred_sem: np.ndarray, pred_inst: np.ndarray,
                       gt_mesh: trimesh.Trimesh, *, num_classes: int, thing_mask: np.ndarray,
                       max_dist_m: float = 0.0, protocol: str = "panoptic_lifting") -> dict:
    """3D mIoU, mAcc, mCov, mWCov, PQ (fractions) of per-vertex labels, both directions.

    pred_sem, pred_inst: int [V] per predicted vertex; gt_mesh.vertex_attributes 'semantic',
    'instance': int [V_gt]; thing_mask: bool [C+1]; max_dist_m > 0: GT vertices farther
    than this from every predicted vertex get label 0 (a miss). Meshes in metres.
    Returns mesh_miou, mesh_macc, mesh_mcov, mesh_mwcov, mesh_pq, mesh_sq, mesh_rq (pred ->
    GT) and the same with suffix _on_pred (GT -> pred), plus protocol and transfer.
    """
    gt_sem, gt_inst = _gt_labels(gt_mesh)
    pv = np.asarray(pred_mesh.vertices, np.float64)
    pred_sem = np.asarray(pred_sem).reshape(-1).astype(np.int64)
    pred_inst = np.asarray(pred_inst).reshape(-1).astype(np.int64)
    if len(pred_sem) != len(pv) or len(pred_inst) != len(pv):
        raise ValueError(f"pred_sem {pred_sem.shape} and pred_inst {pred_inst.shape} must have "
                         f"one entry per predicted vertex ({len(pv)})")
    if len(pv) == 0 or len(gt_mesh.vertices) == 0:
        raise ValueError("pred_mesh and gt_mesh need at least one vertex each")
    thing = np.asarray(thing_mask, bool)
    if thing.shape != (num_classes + 1,):
        raise ValueError(f"thing_mask must be bool [{num_classes + 1}], got {thing.shape}")
    gv = np.asarray(gt_mesh.vertices, np.float64)

    dist, nearest_pred = cKDTree(pv).query(gv, workers=thread_count())
    on_gt_sem, on_gt_inst = pred_sem[nearest_pred], pred_inst[nearest_pred]
    if max_dist_m > 0:
        far = dist > max_dist_m
        on_gt_sem, on_gt_inst = np.where(far, 0, on_gt_sem), np.where(far, 0, on_gt_inst)
    _, nearest_gt = cKDTree(gv).query(pv, workers=thread_count())
    kw = dict(num_classes=num_classes, thing=thing, protocol=protocol)
    fwd = _scores(on_gt_sem, on_gt_inst, gt_sem, gt_inst, **kw)
    back = _scores(pred_sem, pred_inst, gt_sem[nearest_gt], gt_inst[nearest_gt], **kw)
    out = {f"mesh_{k}": v for k, v in fwd.items()}
    out.update({f"mesh_{k}_on_pred": v for k, v in back.items()})
    out.update(protocol=protocol, transfer="nearest vertex")
    return out
