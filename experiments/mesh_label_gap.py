"""Why the labelled mesh scores below the renders: python experiments/mesh_label_gap.py --workdir W.

Reads a finished run (its stage-2 checkpoint, export/panoptic_mesh.ply and test renders;
nothing is written into the workdir) and decomposes the per-vertex mesh mIoU / mCov of
evaluation (evaluation/labels3d.py: every observed GT vertex takes the labels of its nearest
predicted vertex) into:
  a) how the predicted vertices are labelled: the heads at the vertex (export.vertex_labels
     = field), at points off the surface along the SDF normal, composited along rays of
     the training views that see the vertex (as the label heads were trained), a vote of
     the corrected 2D labels the field was trained on, and the association's 3D labels
     (export.vertex_labels = association);
  b) geometry misses: GT vertices whose nearest predicted vertex is far (thin parts);
  c) hardly observed GT vertices (seen by few or no training frames);
  d) GT vertices labelled from small mesh fragments;
  e) per-class IoU of the mesh against the 2D test renders;
plus the same score weighted by GT vertex area (the GT mesh's vertex density varies by
class). "if fixed" gives one group's GT vertices their GT labels: an oracle bound of what
removing that cause could gain, so the causes can be compared.

Measured (honest room, seeds 0-2; export and eval re-run on copies of the workdirs): the
field's mesh, looked up at the test pixels, scores like the renders (mIoU 31.7 / 39.5 / 38.7
against 31.4 / 39.0 / 38.5), so the per-vertex gap is in what the mesh metric scores beyond
the views: surfaces few training views saw (seed 0: 14.7 mIoU on GT vertices seen by 0-2
views, 34.4 on those seen by > 15), finely tessellated thin parts (a chair vertex stands for
3.7 cm^2, a wall vertex for 24.7; area-weighted 26.6 against 22.6). How the field is
queried does not matter (rays composited as in training 22.6, 1 cm inside the surface 23.1,
the vertex 22.6), nor do fragments (no GT vertex takes a small piece's label) or geometry
misses much (GT vertices > 5 cm from the mesh fixed: 28.4). The association's 3D labels of
the same vertices score 72.2 / 78.7 / 73.2 (a vote of the field's own training labels:
60.3 / 68.9 / 60.9): the field does not reproduce its supervision on the mesh, hence
config.export.vertex_labels = "association". Retrained with field.semantic_feature_grad = 1
(seeds 0 / 1) the field's mesh scores 70.1 / 75.6 mIoU, 63.5 / 59.3 mCov, the association's
72.6 / 79.3, 68.4 / 69.1; the same shape of gap stays (at the test pixels 84.8 against the
renders' 82.2; seed 0: 53.9 on GT vertices seen by 0-2 training views, 88.4 by > 15).
"""

import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import app, flags  # noqa: E402

_WORKDIR = flags.DEFINE_string("workdir", None, "Finished run folder (read only).", required=True)
_JSON = flags.DEFINE_string("json", "", "Also write the measurements to this JSON file.")
_VARIANTS = flags.DEFINE_list(
    "variants", ["vertex", "normal-0.01", "normal+0.01", "rays", "vote", "association"],
    "Vertex labellings: vertex (= field) | normal<signed offset m> | rays | vote | association.")
_RAY_VIEWS = flags.DEFINE_integer("ray_views", 3, "Training views composited per vertex (rays).")
_VIS_TOL = flags.DEFINE_float("visibility_tol_m", 0.05, "A view sees a vertex within this of "
                              "its sensor depth (rays variant).")


def _scores(sem, inst, gt_sem, gt_inst, num_classes, weight=None):
    """mIoU, mCov (percent) and per-class IoU of labels [V] against GT [V] (weight: [V] or None)."""
    import numpy as np

    from panrecon_jax.evaluation.instance import coverage
    from panrecon_jax.evaluation.semantic import miou_macc

    n = num_classes + 1
    w = np.ones(len(gt_sem)) if weight is None else np.asarray(weight, np.float64)
    conf = np.zeros((n, n))
    np.add.at(conf, (gt_sem, sem), w)
    if weight is not None:  # miou_macc wants counts: keep 6 significant digits of the areas
        conf = np.round(conf / conf.sum() * 1e9)
    m = miou_macc(conf.astype(np.int64))
    out = {"miou": 100 * m["miou"], "per_class_iou": np.round(100 * m["per_class_iou"], 1)}
    if weight is None:
        out["mcov"] = 100 * coverage(inst, gt_inst)["mcov"]
    return out


def _observations(points, K, c2w, depth_of, margin_m):
    """int [P]: how many frames see each point (evaluation.mesh.observed_mask's test per frame)."""
    import numpy as np

    from panrecon_jax.evaluation.mesh import observed_mask

    count = np.zeros(len(points), np.int64)
    for i in range(len(K)):
        count += observed_mask(points, K=K[i:i + 1], c2w=c2w[i:i + 1],
                               depth=lambda _, i=i: depth_of(i), margin_m=margin_m)
    return count


def _gt_observed(r, margin_m):
    """Observed GT vertices [G, 3], their run-id labels, area [G] m^2 and training views [G]."""
    import numpy as np

    from panrecon_jax.evaluation.mesh import observed_mask

    sc, g = r.scene, r.scene.gt_mesh
    sem = r.classes.remap_table(sc.classes)[np.asarray(g.vertex_attributes["semantic"], np.int64)]
    inst = np.where(r.classes.thing_mask()[sem], np.asarray(g.vertex_attributes["instance"],
                                                            np.int64), 0)
    gv = np.asarray(g.vertices, np.float64)
    area = np.zeros(len(gv))
    np.add.at(area, np.asarray(g.faces).reshape(-1), np.repeat(np.asarray(g.area_faces) / 3, 3))
    seen = observed_mask(gv, K=sc.K, c2w=sc.eval_c2w, depth=sc.eval_depth, margin_m=margin_m)
    train = r.split[0]
    views = _observations(gv[seen], sc.K[train], sc.eval_c2w[train],
                          lambda i: sc.eval_depth(int(train[i])), margin_m)
    return gv[seen], sem[seen], inst[seen], area[seen], views


def _ray_labels(r, params, vertices, normals, ic, thing, *, n_views, tol, chunk=4096):
    """Labels of vertices [P, 3] composited along rays of up to n_views training views each.

    Method side only: the training frames' (sensor) poses and depth decide which views see a
    vertex (within tol of the depth), the most frontal ones are used, and each ray carries
    its pixel's sensor depth, as in training. Vertices no view sees keep the vertex query.
    """
    import jax.numpy as jnp
    import numpy as np

    from panrecon_jax.data import camera
    from panrecon_jax.field import model
    from panrecon_jax.field.rays import Rays
    from panrecon_jax.geometry.views import panoptic_from_probs, vertex_labels

    sc, norm = r.scene, r.norm
    train = r.split[0]
    cand_v, cand_f, cand_cos, cand_d = [], [], [], []
    for f in train:
        depth = np.asarray(sc.depth[int(f)], np.float64)
        seen, pix = camera.visible(vertices, sc.K[f], sc.c2w[f], depth, tol=tol)
        idx = np.flatnonzero(seen)
        view = vertices[idx] - sc.c2w[f][:3, 3]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        cand_v.append(idx)
        cand_f.append(np.full(len(idx), f))
        cand_cos.append(-(view * normals[idx]).sum(1))
        cand_d.append(depth.reshape(-1)[pix[idx]])
    v, f, cos, d = (np.concatenate(a) for a in (cand_v, cand_f, cand_cos, cand_d))
    order = np.lexsort((-cos, v))  # per vertex, most frontal first
    v, f, d = v[order], f[order], d[order]
    first = np.searchsorted(v, v)
    keep = (np.arange(len(v)) - first) < n_views
    v, f, d = v[keep], f[keep], d[keep]
    # rays through the vertex: direction per metre of z-depth, normalised units
    R = sc.c2w[f][:, :3, :3]
    cam_o = sc.c2w[f][:, :3, 3]
    dirs = vertices[v] - cam_o
    z = np.einsum("nij,ni->nj", R, dirs)[:, 2]  # camera-frame z of the vertex
    dirs = dirs / z[:, None] / norm.scale
    origin = (cam_o - norm.center) / norm.scale
    fn = model.ray_renderer(r.config.field, labels=True)
    sem_p, ins_p = [], []
    for i in range(0, len(v), chunk):
        sl = slice(i, min(i + chunk, len(v)))
        n = sl.stop - sl.start
        pad = lambda a: np.concatenate([a, np.repeat(a[-1:], chunk - n, 0)]).astype(np.float32)
        rays = Rays(jnp.asarray(pad(origin[sl])), jnp.asarray(pad(dirs[sl])),
                    jnp.asarray(pad(d[sl])), jnp.asarray(norm.scale, jnp.float32))
        o = fn(params, rays)
        sem_p.append(np.asarray(o["semantic"])[:n])
        ins_p.append(np.asarray(o["instance"])[:n])
    sem_p, ins_p = np.concatenate(sem_p), np.concatenate(ins_p)
    base = vertex_labels(params, vertices, norm, r.config.field, thing, instance_class=ic)
    S = np.zeros((len(vertices), sem_p.shape[1]))
    I = np.zeros((len(vertices), ins_p.shape[1]))
    np.add.at(S, v, sem_p)
    np.add.at(I, v, ins_p)
    has = np.bincount(v, minlength=len(vertices)) > 0
    sem, ins = panoptic_from_probs(S[has], I[has], thing, instance_class=ic)
    out_s, out_i = base["semantic"].copy(), base["instance"].copy()
    out_s[has], out_i[has] = sem, ins
    return out_s, out_i, float(has.mean())


def _vote_labels(r, vertices, ic, thing, *, tol):
    """Labels of vertices [P, 3] by a vote of the corrected 2D labels the field was trained on.

    Method side only: every training frame whose sensor depth puts the vertex within tol
    adds its pixel's corrected class and global id (association/semantic, instance; pixels the
    instance loss ignores cast no instance vote). Shows whether the field reproduces its own supervision on the mesh.
    """
    import numpy as np

    from panrecon_jax import workdir as wd
    from panrecon_jax.data import camera
    from panrecon_jax.geometry.views import panoptic_from_probs

    sc, train = r.scene, r.split[0]
    n_ids = len(ic) if ic is not None else int(r.config.field.max_instances)
    sem_votes = np.zeros((len(vertices), r.classes.num_classes + 1))
    ins_votes = np.zeros((len(vertices), n_ids))
    for k, f in enumerate(train):
        seen, pix = camera.visible(vertices, sc.K[f], sc.c2w[f], np.asarray(sc.depth[int(f)]),
                                   tol=tol)
        sem = wd.read_image(r.path("association", "semantic", f"{k:05d}.png"), unchanged=True)
        ins = wd.read_image(r.path("association", "instance", f"{k:05d}.png"), unchanged=True)
        ign = wd.read_image(r.path("association", "ignore", f"{k:05d}.png"), unchanged=True)
        idx = np.flatnonzero(seen)
        p = pix[idx]
        s_lab = sem.reshape(-1)[p].astype(np.int64)
        np.add.at(sem_votes, (idx[s_lab > 0], s_lab[s_lab > 0]), 1.0)
        ok = ign.reshape(-1)[p] == 0  # the instance loss's ignore mask
        i_lab = np.minimum(ins.reshape(-1)[p[ok]].astype(np.int64), n_ids - 1)
        np.add.at(ins_votes, (idx[ok], i_lab), 1.0)
    sem_votes[:, 0] = 0.5  # unknown only where nothing voted
    return panoptic_from_probs(sem_votes, ins_votes, thing, instance_class=ic)


def _variant_labels(r, params, name, all_vertices, used, ic, thing, **ray_kw):
    """(semantic, instance) int [P] of predicted vertices all_vertices[used] under `name`."""
    import numpy as np

    from panrecon_jax.geometry.views import query_points, vertex_labels

    vertices = all_vertices[used]
    grad = query_points(params, vertices, r.norm, r.config.field, labels=False)["grad"]
    normals = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-9)
    if name == "vertex":
        lab = vertex_labels(params, vertices, r.norm, r.config.field, thing, instance_class=ic)
        return lab["semantic"], lab["instance"], {}
    if name.startswith("normal"):
        offset_m = float(name[len("normal"):])
        lab = vertex_labels(params, vertices + offset_m * normals, r.norm, r.config.field, thing,
                            instance_class=ic)
        return lab["semantic"], lab["instance"], {}
    if name == "rays":
        s, i, share = _ray_labels(r, params, vertices, normals, ic, thing, **ray_kw)
        return s, i, {"share_with_views": share}
    if name in ("association", "field"):  # export's own switch (stages._mesh_labels)
        from panrecon_jax.stages import _mesh_labels

        was = r.config.export.vertex_labels
        r.config.export.vertex_labels = name
        lab = _mesh_labels(r, vertices, vertex_labels(params, vertices, r.norm, r.config.field,
                                                      thing, instance_class=ic), thing)
        r.config.export.vertex_labels = was
        return lab["semantic"], lab["instance"], {}
    if name == "vote":
        s, i = _vote_labels(r, vertices, ic, thing, tol=ray_kw["tol"])
        return s, i, {}
    raise ValueError(f"--variants: unknown labelling {name!r} (vertex | normal<offset m> | "
                     "rays | vote | field | association)")


def _view_per_class(r, thing):
    """2D mIoU, mCov (percent) and per-class IoU of the export's test renders against GT."""
    import numpy as np

    from panrecon_jax import stages

    test = stages._test_scene(r)
    preds = [stages._read_test_render(r.path("export", "renders"), n, test.height, test.width)
             for n in test.names]
    if any(p is None for p in preds):
        return None
    remap = r.classes.remap_table(test.classes)
    gt_sem = remap[np.asarray(test.semantic[:], np.int64)].reshape(-1)
    gt_ins = np.where(thing[gt_sem], np.asarray(test.instance[:], np.int64).reshape(-1), 0)
    sem = np.stack([p["semantic"] for p in preds]).reshape(-1)
    ins = np.stack([p["instance"] for p in preds]).reshape(-1)
    return _scores(sem, ins, gt_sem, gt_ins, r.classes.num_classes)


def _mesh_at_test_pixels(r, ply, thing):
    """The mesh's labels and the 2D renders scored on the same test pixels (GT depth > 0).

    Each pixel's GT surface point takes the labels of its nearest predicted vertex: if the
    mesh scores like the renders here, the mesh's labels are as good as the renders where
    the test views look, and a lower per-vertex score comes from what else it scores.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    from panrecon_jax import stages
    from panrecon_jax.data import camera

    test = stages._test_scene(r)
    remap = r.classes.remap_table(test.classes)
    tree = cKDTree(np.asarray(ply["vertices"], np.float64))
    cols = {k: [] for k in ("mesh_sem", "mesh_ins", "view_sem", "view_ins", "gt_sem", "gt_ins")}
    for k, name in enumerate(test.names):
        view = stages._read_test_render(r.path("export", "renders"), name, test.height, test.width)
        if view is None:
            return None
        d = test.eval_depth(k).reshape(-1)
        ok = d > 0
        uv = camera.pixel_grid(test.height, test.width).reshape(-1, 2)[ok]
        c2w = test.eval_c2w[k]
        pts = (camera.camera_dirs(test.K[k], uv) * d[ok, None]) @ c2w[:3, :3].T + c2w[:3, 3]
        nn = tree.query(pts, workers=1)[1]
        gs = remap[np.asarray(test.semantic[k], np.int64).reshape(-1)[ok]]
        cols["gt_sem"].append(gs)
        cols["gt_ins"].append(np.where(thing[gs], np.asarray(test.instance[k], np.int64)
                                       .reshape(-1)[ok], 0))
        cols["mesh_sem"].append(ply["semantic"][nn])
        cols["mesh_ins"].append(ply["instance"][nn])
        cols["view_sem"].append(view["semantic"].reshape(-1)[ok])
        cols["view_ins"].append(view["instance"].reshape(-1)[ok])
    c = {k: np.concatenate(v).astype(np.int64) for k, v in cols.items()}
    n = r.classes.num_classes
    return {"mesh": _scores(c["mesh_sem"], c["mesh_ins"], c["gt_sem"], c["gt_ins"], n),
            "view_2d": _scores(c["view_sem"], c["view_ins"], c["gt_sem"], c["gt_ins"], n),
            "same_class_pct": round(100 * float((c["mesh_sem"] == c["view_sem"]).mean()), 2)}


def measure(r, *, variants, ray_views, vis_tol):
    """The decomposition (see module docstring) of run r as a JSON-able dict."""
    import numpy as np
    import trimesh
    from scipy.spatial import cKDTree

    from panrecon_jax import stages
    from panrecon_jax.evaluation.labels3d import mesh_label_metrics, observed_gt_in_run_ids
    from panrecon_jax.export.meshes import read_labelled_ply

    t0 = time.time()
    C, thing = r.classes.num_classes, r.classes.thing_mask()
    margin = float(r.config.eval.cull_margin_m)
    ply = read_labelled_ply(r.path("export", "panoptic_mesh.ply"))
    pv = np.asarray(ply["vertices"], np.float64)
    gv, gs, gi, area, views = _gt_observed(r, margin)
    dist, nn = cKDTree(pv).query(gv, workers=1)
    out = {"workdir": str(r.dir), "classes": r.classes.names,
           "num_gt_observed": int(len(gv)), "num_pred_vertices": int(len(pv))}
    # evaluation's own number, recomputed through its code path
    gt_mesh = observed_gt_in_run_ids(r.scene, r.classes, margin_m=margin)
    ev = mesh_label_metrics(trimesh.Trimesh(pv, ply["faces"], process=False), ply["semantic"],
                            ply["instance"], gt_mesh, num_classes=C, thing_mask=thing,
                            max_dist_m=float(r.config.eval.mesh_label_max_dist_m))
    out["eval"] = {k: 100 * ev[k] for k in ("mesh_miou", "mesh_mcov", "mesh_miou_on_pred",
                                            "mesh_mcov_on_pred")}
    sem, ins = ply["semantic"][nn].astype(np.int64), ply["instance"][nn].astype(np.int64)
    base = _scores(sem, ins, gs, gi, C)
    out["export_labels"] = base
    out["export_labels_area_weighted"] = _scores(sem, ins, gs, gi, C, weight=area)
    out["view_2d"] = _view_per_class(r, thing)
    out["at_test_pixels"] = _mesh_at_test_pixels(r, ply, thing)

    best_id = _best_pred_instance(ins, gi)

    def fixed(mask):  # the group's GT vertices get their GT class and their instance's pred id
        s = _scores(np.where(mask, gs, sem), np.where(mask, best_id[gi], ins), gs, gi, C)
        return {"share": round(100 * float(mask.mean()), 2), "miou": s["miou"], "mcov": s["mcov"],
                "class_acc_in_group": round(100 * float((sem[mask] == gs[mask]).mean()), 1)
                if mask.any() else None}

    # b) geometry misses
    out["nearest_pred_dist_cm"] = {f"p{q}": round(100 * float(np.percentile(dist, q)), 2)
                                   for q in (50, 90, 95, 99)}
    out["far"] = {f">{cm}cm": fixed(dist > cm / 100) for cm in (1, 2, 5, 10)}
    out["far_share_per_class"] = {r.classes.names[c - 1]: round(100 * float((dist[gs == c] > 0.02).mean()), 1)
                                  for c in range(1, C + 1) if (gs == c).any()}
    # c) hardly observed
    out["train_views"] = {f"<={k}": fixed(views <= k) for k in (0, 2, 5)}
    test = r.split[1]
    test_views = _observations(gv, r.scene.K[test], r.scene.eval_c2w[test],
                               lambda i: r.scene.eval_depth(int(test[i])), margin)

    def only(mask):  # the score on the group's GT vertices alone
        s = _scores(sem[mask], ins[mask], gs[mask], gi[mask], C)
        return {"share": round(100 * float(mask.mean()), 2), "miou": s["miou"], "mcov": s["mcov"],
                "per_class_iou": s["per_class_iou"]}
    out["only_train_views"] = {f"{lo}-{hi}": only((views >= lo) & (views <= hi))
                               for lo, hi in ((0, 2), (3, 5), (6, 15), (16, 10 ** 6))}
    out["only_test_visible"] = only(test_views > 0)
    out["only_test_invisible"] = only(test_views == 0)
    out["gt_duplicate_vertices_pct"] = round(100 * (1 - len(np.unique(gv, axis=0)) / len(gv)), 2)
    out["observed_margin_1cm"] = only(_observations(
        gv, r.scene.K, r.scene.eval_c2w, r.scene.eval_depth, 0.01) > 0)
    out["gt_vertex_area_cm2_median_per_class"] = {
        r.classes.names[c - 1]: round(1e4 * float(np.median(area[gs == c])), 2)
        for c in range(1, C + 1) if (gs == c).any()}
    # d) fragments: the predicted component each GT vertex was labelled from
    mesh = trimesh.Trimesh(pv, ply["faces"], process=False)
    comp = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    vcomp = np.full(len(pv), -1)
    vcomp[np.asarray(ply["faces"]).reshape(-1)] = np.repeat(comp, 3)
    sizes = np.bincount(comp)
    share = sizes[vcomp[nn]] / sizes.max()
    out["components"] = {"count": int(len(sizes)), "largest_faces": int(sizes.max()),
                         "faces_outside_largest_pct": round(100 * (1 - sizes.max() / sizes.sum()), 2)}
    out["fragment"] = {f"<{int(100 * s)}%": fixed(share < s) for s in (0.01, 0.1, 0.5, 1.0)}
    # everything else: near, observed, main component, wrongly labelled
    rest = (dist <= 0.02) & (views > 2)
    out["near_and_observed"] = fixed(rest)
    out["all_fixed"] = fixed(np.ones(len(gv), bool))
    out["wrong_class_confusions_near"] = _top_confusions(sem[rest], gs[rest], r.classes.names)
    # a) labellings of the predicted vertices (only those some GT vertex takes its label from)
    params = stages._final_params(r)
    ic = stages._instance_class(r)
    used = np.unique(nn)
    out["labelling"] = {}
    for name in variants:
        t = time.time()
        s_u, i_u, extra = _variant_labels(r, params, name, pv, used, ic, thing,
                                          n_views=ray_views, tol=vis_tol)
        s_all, i_all = np.zeros(len(pv), np.int64), np.zeros(len(pv), np.int64)
        s_all[used], i_all[used] = s_u, i_u
        sc = _scores(s_all[nn], i_all[nn], gs, gi, C)
        sc.update(extra, seconds=round(time.time() - t, 1),
                  same_as_export_pct=round(100 * float((s_all[nn] == sem).mean()), 2))
        out["labelling"][name] = sc
        print(f"  {name}: mIoU {sc['miou']:.2f} mCov {sc['mcov']:.2f} ({sc['seconds']} s)",
              file=sys.stderr)
    out["seconds"] = round(time.time() - t0, 1)
    return out


def _best_pred_instance(pred_inst, gt_inst):
    """int [max GT id + 1]: per GT instance the predicted id covering most of it (0 for none),
    or a fresh id where none does (the instance oracle of a fixed group)."""
    import numpy as np

    out = np.zeros(int(gt_inst.max()) + 1, np.int64)
    fresh = int(pred_inst.max()) + 1
    for g in np.unique(gt_inst[gt_inst > 0]):
        p = pred_inst[(gt_inst == g) & (pred_inst > 0)]
        out[g] = np.bincount(p).argmax() if len(p) else fresh + g
    return out


def _top_confusions(pred, gt, names, k=8):
    """The k most frequent (GT class -> predicted class) errors, as percent of the vertices."""
    import numpy as np

    wrong = pred != gt
    pairs, counts = np.unique(np.stack([gt[wrong], pred[wrong]], 1), axis=0, return_counts=True)
    label = lambda c: "void" if c == 0 else names[c - 1]
    top = np.argsort(-counts)[:k]
    return {f"{label(pairs[j, 0])}->{label(pairs[j, 1])}": round(100 * counts[j] / len(gt), 2)
            for j in top}


def main(argv):
    del argv
    import numpy as np

    from panrecon_jax import pipeline

    r = pipeline.Run(pipeline.load_run_config(_WORKDIR.value))
    out = measure(r, variants=list(_VARIANTS.value), ray_views=int(_RAY_VIEWS.value),
                  vis_tol=float(_VIS_TOL.value))
    text = json.dumps(out, indent=1, default=lambda o: np.asarray(o).tolist())
    print(text)
    if _JSON.value:
        with open(_JSON.value, "w") as f:
            f.write(text)


if __name__ == "__main__":
    app.run(main)
