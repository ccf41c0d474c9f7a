"""The pipeline's six stages as functions of a `pipeline.Run` (thin: each calls its package).

Each writes its outputs under the run's workdir; `pipeline.run` writes the stage marker
after the function returns, so a stage killed halfway is re-run (and resumes inside, where
its package supports it: perception per frame, training from the last checkpoint).
"""

from __future__ import annotations

import contextlib
import functools
import shutil
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from panrecon_jax import workdir as wd


def _train_scene(r):
    return r.scene.select(r.split[0])


def _test_scene(r):
    return r.scene.select(r.split[1])


@contextlib.contextmanager
def _scratch_dir(r, prefix: str):
    """A temporary folder in the workdir for a stage's large intermediate files, removed
    after; a killed run's leftovers of the same prefix go first (the run holds the lock)."""
    for stale in r.dir.glob(prefix + "*"):
        shutil.rmtree(stale, ignore_errors=True)
    with tempfile.TemporaryDirectory(prefix=prefix, dir=r.dir) as tmp:
        yield Path(tmp)


def _train_data(r, scene, cache: Path, labels=None, features=None):
    """TrainData of scene's frames (+ stage 2's labels: (semantic, instance), two lazy
    sequences of [H, W] maps, so a multi-host process's lazy stacks decode a map only where
    it is used): in memory, or, when they will stay on the host in training
    (batcher.frames_on_host), streamed a frame at a time into memory-mapped files in cache."""
    from panrecon_jax.data.scene import LazyFrames
    from panrecon_jax.train.batcher import TrainData, frames_gib, frames_on_host, stack_frames

    if labels is not None and (len(labels) != 2 or len(labels[0]) != len(labels[1])):
        raise ValueError("stage 2's labels must be (semantic, instance) maps of as many frames")
    gib = frames_gib(scene.num_frames, scene.height, scene.width, labels=labels is not None,
                     features=features)
    streamed = frames_on_host(r.config, gib)
    if bool(r.config.train.distributed):  # each process reads its own frames (distributed.py)
        data = TrainData.from_scene(scene, lazy=True)
        if labels is None:
            return data
        hw = (scene.height, scene.width)
        return data.with_labels(*(LazyFrames(range(len(maps)), maps.__getitem__, hw, np.uint16)
                                  for maps in labels), features)
    data = TrainData.from_scene(scene, cache_dir=cache if streamed else None)
    if labels is None:
        return data
    semantic, instance = labels
    both = stack_frames(len(semantic), lambda f: np.stack([semantic[f], instance[f]]),
                        np.uint16, cache / "labels.npy" if streamed else None)
    return data.with_labels(both[:, 0], both[:, 1], features)


def _hole_share(depth) -> float:
    """Share of pixels without depth (<= 0) of depth [N, H, W] m, read a frame at a time."""
    holes = sum(int(np.count_nonzero(np.asarray(depth[i], np.float32) <= 0))
                for i in range(len(depth)))
    return holes / max(int(np.prod(depth.shape)), 1)


# ---- perception -------------------------------------------------------------------------
def run_perception(r) -> None:
    """Per-frame masks, semantic maps and PCA features of the training frames."""
    from panrecon_jax.perception.stage import run_perception as perceive

    done = perceive(_train_scene(r), r.config, r.dir)
    r.log(f"  {len(done['frames'])} frames labelled -> {r.path('perception')}")


# ---- stage 1 ----------------------------------------------------------------------------
def _mesh_of(r, params) -> "trimesh.Trimesh":  # noqa: F821
    from panrecon_jax.data.scene import SceneNorm
    from panrecon_jax.field.model import FieldSpec
    from panrecon_jax.geometry.mesh import extract_mesh

    g = r.config.geometry
    spec = FieldSpec.from_config(r.config.field)
    # walls and floors lie on the faces of the depth box: pad it so marching cubes sees both
    # sides of them (the field's own box is 10 % larger, so the padded grid stays inside it)
    pad = float(g.box_pad_frac) * float((r.norm.bounds_max - r.norm.bounds_min).max())
    box = SceneNorm(r.norm.center, r.norm.scale, r.norm.bounds_min - pad, r.norm.bounds_max + pad)
    return extract_mesh(_sdf_fn(spec), box, resolution=int(g.mesh_resolution),
                        chunk=int(g.chunk), min_fragment_frac=float(g.min_fragment_frac),
                        block=int(g.block), margin=float(g.coarse_margin), params=params)


def _mesh_voxel_m(r) -> float:
    """Edge of a marching-cubes cell of _mesh_of, metres."""
    g = r.config.geometry
    extent = float((r.norm.bounds_max - r.norm.bounds_min).max())
    return extent * (1.0 + 2.0 * float(g.box_pad_frac)) / int(g.mesh_resolution)


MESH_GEOMETRY = "mesh_geometry.json"  # stage1/: what its mesh and mesh metrics were made from


def _geometry_fingerprint(r, params) -> str:
    """sha256 of all that _mesh_of's mesh depends on: the SDF's params (geometry table and
    SDF head), the field spec, the geometry config and the scene box."""
    import hashlib
    import json

    import jax

    from panrecon_jax.field.model import FieldSpec

    h = hashlib.sha256(repr(FieldSpec.from_config(r.config.field)).encode())
    h.update(json.dumps(r.config.geometry.to_dict(), sort_keys=True).encode())
    n = r.norm
    h.update(np.concatenate([np.ravel(n.center), [n.scale], np.ravel(n.bounds_min),
                             np.ravel(n.bounds_max)]).astype(np.float64).tobytes())
    for leaf in jax.tree.leaves({"grid": params["grid"]["geometry"], "sdf": params["sdf"]}):
        a = np.ascontiguousarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _mesh_metric_settings(r) -> dict:
    """What _mesh_metrics' numbers depend on besides the mesh: the metric's version and
    settings, and the ground truth it compares with (GT mesh, eval poses, depth)."""
    import hashlib

    from panrecon_jax.evaluation.mesh import METRICS_VERSION

    e, scene = r.config.eval, r.scene
    gt = hashlib.sha256()
    if scene.gt_mesh is not None:
        n = len(scene.eval_c2w)
        for a in (scene.gt_mesh.vertices, scene.gt_mesh.faces, scene.K, scene.eval_c2w,
                  scene.eval_depth(0), scene.eval_depth(n - 1)):
            gt.update(np.ascontiguousarray(a).tobytes())
    return {"version": METRICS_VERSION, "mesh_samples": int(e.mesh_samples),
            "fscore_threshold_m": float(e.fscore_threshold_m),
            "cull_margin_m": float(e.cull_margin_m), "seed": int(r.config.seed),
            "gt_sha256": gt.hexdigest() if scene.gt_mesh is not None else None}


def _stage1_mesh_metrics(r, record: dict | None) -> dict | None:
    """Stage 1's mesh_metrics.json if its record says they were made as eval would make
    them now (None: no record, no file, or other settings or GT)."""
    path = r.path("stage1", "mesh_metrics.json")
    settings = None if record is None else record.get("mesh_metric_settings")
    if not isinstance(settings, dict) or settings.get("gt_sha256") is None or \
            not path.is_file() or settings != _mesh_metric_settings(r):
        return None  # (no GT mesh: stage 1 wrote no metrics, any file there is another run's)
    try:
        return wd.read_json(path)
    except (OSError, ValueError):  # damaged: recompute
        return None


def _stage1_geometry(r, params) -> dict | None:
    """Stage 1's mesh record (MESH_GEOMETRY) if params' geometry is the one it was made
    from (stage 2 with train.stage2_frozen leaves it as it was), else None."""
    path = r.path("stage1", MESH_GEOMETRY)
    if not path.is_file() or not r.path("stage1", "mesh.ply").is_file():
        return None
    try:
        record = wd.read_json(path)
    except (OSError, ValueError):  # damaged: recompute rather than trust or fail
        return None
    ok = isinstance(record, dict) and record.get("geometry_sha256") == \
        _geometry_fingerprint(r, params)
    return record if ok else None


def _trace_guide(r, vertices: np.ndarray, faces: np.ndarray):
    """The renders' TraceGuide from the field's own mesh (None: export.trace_start_voxels 0)."""
    from panrecon_jax.geometry.views import TraceGuide

    voxels = float(r.config.export.trace_start_voxels)
    if voxels <= 0:
        return None
    voxel = _mesh_voxel_m(r)
    step = float(r.config.export.trace_step_voxels) * voxel
    return TraceGuide(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                      margin_m=voxels * voxel, step_m=step if step > 0 else np.inf)


@functools.lru_cache(maxsize=4)
def _sdf_fn(spec):
    """sdf(params, x_n) with the spec bound: one object per spec, so meshing compiles once."""
    return functools.partial(_sdf_params_first, spec=spec)


def _sdf_params_first(params, x_n, *, spec):
    from panrecon_jax.field.model import sdf

    return sdf(params, x_n, spec)


def _mesh_metrics(r, mesh) -> dict | None:
    """Acc / Comp / Chamfer-L1 / F-score against the GT mesh, culled to what all cameras saw."""
    if r.scene.gt_mesh is None:
        return None
    from panrecon_jax.evaluation.mesh import mesh_metrics

    e = r.config.eval
    m = mesh_metrics(mesh, r.scene.gt_mesh, K=r.scene.K, c2w=r.scene.eval_c2w,
                     depth=r.scene.eval_depth,  # exact poses / depth: GT-side cull
                     n_samples=int(e.mesh_samples), threshold_m=float(e.fscore_threshold_m),
                     seed=int(r.config.seed), cull_margin_m=float(e.cull_margin_m))
    return {k: float(m[k]) for k in ("acc_cm", "comp_cm", "chamfer_l1_cm", "fscore_5cm")}


def run_stage1(r) -> None:
    """Geometry and colour field from RGB-D alone, then its mesh (for the association)."""
    from panrecon_jax.geometry.mesh import save_mesh_ply
    from panrecon_jax.train import loop

    with _scratch_dir(r, ".frames_stage1_") as cache:
        data = _train_data(r, _train_scene(r), cache)
        params = loop.train(r.config, 1, data, r.norm, r.path("stage1"))
        del data
    mesh = _mesh_of(r, params)
    save_mesh_ply(mesh, r.path("stage1", "mesh.ply"))
    r.log(f"  stage-1 mesh: {len(mesh.vertices)} vertices -> {r.path('stage1', 'mesh.ply')}")
    metrics = _mesh_metrics(r, mesh)
    if metrics is not None:
        wd.write_json(r.path("stage1", "mesh_metrics.json"), metrics)
        r.log("  stage-1 mesh vs GT: " + ", ".join(f"{k} {v:.3f}" for k, v in metrics.items()))
    wd.write_json(r.path("stage1", MESH_GEOMETRY), {
        "geometry_sha256": _geometry_fingerprint(r, params),
        "mesh_metric_settings": _mesh_metric_settings(r)})


# ---- association ------------------------------------------------------------------------
def run_association(r) -> None:
    """3D instances on the stage-1 mesh; associated and corrected 2D labels."""
    from panrecon_jax.association.associate import associate
    from panrecon_jax.association.store import save_association
    from panrecon_jax.geometry.mesh import load_mesh_ply
    from panrecon_jax.perception.stage import load_perception

    scene = _train_scene(r)
    mesh = load_mesh_ply(r.path("stage1", "mesh.ply"))
    labels, _ = load_perception(r.dir, scene.names, lazy=True)
    depth = scene.depth  # read a frame at a time where the loader is lazy (LazyFrames)
    # the hole depth goes to a memory-mapped file a frame at a time (long scenes: no stack);
    # a killed run's leftover is removed (this run holds the workdir's lock)
    with _scratch_dir(r, ".hole_depth_") as tmp:
        rendered = _fallback_depth(r, scene, depth, mesh, tmp / "hole_depth.npy")
        result = associate(mesh, scene.K, scene.c2w, depth, labels, r.classes,
                           r.config.association, rendered_depth=rendered,
                           gt_boxes_of=_gt_boxes(r))
        del rendered
    save_association(result, r.dir)
    what = (f"per-frame labels passed on, no 3D instances (up to {result.num_instances} masks "
            "a frame)" if result.stats.get("per_frame_masks") is not None
            else f"{result.num_instances} 3D instances")
    r.log(f"  {what} ({result.method}) -> {r.path('association')}")
    if result.stats.get("misoriented_stuff_joined"):
        r.log(f"  {result.stats['misoriented_stuff_joined']} superfaces of up-facing stuff "
              f"({', '.join(result.stats['up_facing_classes'])}) faced sideways or down and "
              "joined the thing beside them")
    if result.stats.get("parts_split_off"):
        r.log(f"  {result.stats['parts_split_off']} parts of instances that their own surface "
              "does not connect took ids of their own (3D labels only)")


def _gt_boxes(r) -> np.ndarray | None:
    """float [B, 2, 3] m: GT thing boxes for the gt_boxes REFERENCE only (None otherwise)."""
    if str(r.config.association.method) != "gt_boxes":
        return None
    from panrecon_jax.association.gt_boxes import WARNING, instance_boxes

    g = r.scene.gt_mesh
    if g is None or r.scene.classes is None or "instance" not in g.vertex_attributes:
        raise ValueError("config.association.method='gt_boxes' needs a scene with a GT mesh "
                         "carrying per-vertex semantic and instance ids")
    r.log(f"  WARNING: {WARNING}")
    sem = r.classes.remap_table(r.scene.classes)[np.asarray(g.vertex_attributes["semantic"],
                                                            np.int64)]
    return instance_boxes(np.asarray(g.vertices, np.float64), g.vertex_attributes["instance"],
                          r.classes.thing_mask()[sem])[1]


def _fallback_depth(r, scene, depth: np.ndarray, mesh, path: Path) -> np.ndarray | None:
    """float32 [N, H, W] m memory-mapped from `path`: the depth of the holes, sphere-traced on
    the stage-1 field or a z-buffer raster of the stage-1 mesh (config.association.hole_depth);
    None if the depth has no holes."""
    from panrecon_jax.streaming import save_npy_frames

    holes = _hole_share(depth)
    if holes < float(r.config.association.render_fallback_min_holes):
        return None
    by_mesh = str(r.config.association.hole_depth) == "mesh"
    if by_mesh:
        from panrecon_jax.association import visibility

        r.log(f"  {holes:.1%} of depth pixels are holes: a z-buffer raster of the stage-1 mesh")
        frame_depth = visibility.mesh_depth_frames(mesh, scene.K, scene.c2w,
                                                   (scene.height, scene.width))
    else:
        frame_depth = _traced_hole_depth(r, scene, depth, holes)
    bar = tqdm(total=scene.num_frames, desc="hole depth", leave=False)
    lock = threading.Lock()  # read runs on several threads where by_mesh

    def read(i: int) -> np.ndarray:
        out = frame_depth(i)
        with lock:
            bar.update()
        return out

    # the raster's NumPy work runs on several threads; the tracer's XLA programs use the cores
    # already
    save_npy_frames(path, scene.num_frames, read, np.float32, threads=by_mesh)
    bar.close()
    return np.load(path, mmap_mode="r")


def _traced_hole_depth(r, scene, depth, holes: float):
    """fn(frame) -> float32 [H, W] m: the frame's depth with its holes sphere-traced on the
    stage-1 field (the sky test first where association.sky_cells is set)."""
    from panrecon_jax.geometry.views import empty_space, fill_depth_holes
    from panrecon_jax.train import loop

    params = loop.load_params(r.config, 1, r.path("stage1"))
    r.log(f"  {holes:.1%} of depth pixels are holes: tracing them on the stage-1 field")
    cells, g = int(r.config.association.sky_cells), r.config.geometry
    empty = None if not cells else empty_space(params, r.config.field, cells=cells,
                                               block=int(g.block), margin=float(g.coarse_margin),
                                               chunk=int(g.chunk))
    if empty is not None:
        r.log(f"  sky test: {empty.near.mean():.2%} of {cells}^3 cells near the surface "
              f"({empty.num_queries} SDF queries); rays passing none are not traced")
    return lambda i: fill_depth_holes(params, r.norm, r.config.field, scene.K[i], scene.c2w[i],
                                      depth[i], empty=empty)


# ---- stage 2 ----------------------------------------------------------------------------
def run_stage2(r) -> None:
    """The panoptic field: geometry, colour, semantics (+ distilled features), instances."""
    from panrecon_jax.association.store import frame_maps
    from panrecon_jax.perception.stage import load_perception
    from panrecon_jax.train import loop

    scene = _train_scene(r)
    _, features = load_perception(r.dir, scene.names, lazy=True)  # features memory-mapped
    if features is not None and features.shape[-1] != int(r.config.field.feature_dim):
        raise ValueError(f"config.field.feature_dim={r.config.field.feature_dim} but perception "
                         f"wrote {features.shape[-1]}-d features "
                         f"(config.perception.features.pca_dim): set them equal")
    # thing pixels of dropped (unmatched) masks carry instance 0: the step puts no loss there
    labels = (frame_maps(r.dir, "semantic"), frame_maps(r.dir, "instance"))  # read lazily
    init = loop.load_params(r.config, 1, r.path("stage1")) \
        if r.config.train.stage2_init == "stage1" else None
    with _scratch_dir(r, ".frames_stage2_") as cache:
        data = _train_data(r, scene, cache, labels, features)
        loop.train(r.config, 2, data, r.norm, r.path("stage2"), init_params=init)
        del data


# ---- export -----------------------------------------------------------------------------
def run_export(r) -> None:
    """Panoptic mesh (+ coloured variants, GLB), point cloud, renders, classes.json."""
    from panrecon_jax.data.camera import up_from_cameras
    from panrecon_jax.export.stage import write_exports
    from panrecon_jax.geometry.mesh import load_mesh_ply, save_mesh_ply
    from panrecon_jax.geometry.views import surface_render_fn, vertex_labels
    from panrecon_jax.train import loop

    point_labels = _association_point_labels(r)  # a bad key fails before any rendering
    params = loop.load_params(r.config, 2, r.path("stage2"))
    if _stage1_geometry(r, params) is not None:  # the same SDF: the same mesh, not re-extracted
        mesh = load_mesh_ply(r.path("stage1", "mesh.ply"))
        wd.copy_file(r.path("stage1", "mesh.ply"), r.path("stage2", "mesh.ply"))
        r.log("  stage 2 kept stage 1's geometry: its mesh is stage 1's")
    else:
        mesh = _mesh_of(r, params)
        save_mesh_ply(mesh, r.path("stage2", "mesh.ply"))
    thing = r.classes.thing_mask()
    params = _instances_from_head(r, params, np.asarray(mesh.vertices), thing)
    ic = _instance_class(r)
    lab = _mesh_labels(r, np.asarray(mesh.vertices), vertex_labels(
        params, np.asarray(mesh.vertices), r.norm, r.config.field, thing, instance_class=ic),
        thing)
    test = _test_scene(r) if len(r.split[1]) else _train_scene(r).select([0])
    views = {"K": test.K, "c2w": test.c2w, "names": test.names, "height": test.height,
             "width": test.width, "depth_range": _depth_range(test)}
    render_fn = surface_render_fn(params, r.norm, r.config.field, thing, instance_class=ic,
                                  min_segment_share=float(r.config.export.min_segment_share),
                                  guide=_trace_guide(r, mesh.vertices, mesh.faces),
                                  point_labels=point_labels)
    summary = write_exports(
        r.dir, r.classes, r.config.export,
        mesh={"vertices": np.asarray(mesh.vertices), "faces": np.asarray(mesh.faces),
              "semantic": lab["semantic"], "instance": lab["instance"], "rgb": lab["rgb"]},
        render_fn=render_fn, views=views, up=up_from_cameras(r.scene.c2w),
        scene=str(r.config.data.scene) or str(r.config.name))
    r.log(f"  {len(summary['files'])} files -> {r.path('export')}")


def _mesh_labels(r, vertices: np.ndarray, lab: dict, thing: np.ndarray) -> dict:
    """lab ('semantic', 'instance' int32 [V] from the field) as config.export.vertex_labels.

    association: each vertex [V, 3] m takes the association's class and 3D instance of its
    nearest stage-1 vertex, the field's labels only where the association has no class
    (measured in experiments/mesh_label_gap.py); per-frame methods have no 3D labels.
    """
    from panrecon_jax.geometry.views import override_labels

    label_points = _association_labeller(r, "vertex_labels")
    if label_points is None:
        if str(r.config.export.vertex_labels) != "field":
            r.log("  per-frame association: no 3D labels, the mesh takes the field's")
        return lab
    sem, ins = override_labels(lab["semantic"], lab["instance"], *label_points(vertices), thing)
    return {**lab, "semantic": sem, "instance": np.where(thing[sem], ins, 0).astype(np.int32)}


def _render_labels_of(r) -> str:
    """Where the scored views' labels come from: "association" (3D labels at the surface,
    the heads where it has no class) or "field" (the heads; also every volume render and
    the per-frame methods)."""
    from panrecon_jax.association.associate import PER_FRAME_METHODS

    if (str(r.config.eval.render) == "volume"
            or str(r.config.association.method) in PER_FRAME_METHODS):
        return "field"
    return str(r.config.export.render_labels)


def _association_point_labels(r):
    """point_labels for surface_render_fn as config.export.render_labels (see
    _association_labeller)."""
    return _association_labeller(r, "render_labels")


def _association_labeller(r, key: str):
    """config.export.<key> (vertex_labels or render_labels) as a labeller: association ->
    f(points [N, 3] m) -> (class, 3D instance) of each point's nearest stage-1 vertex, from
    association/vertices.npz; None -> the field's heads (field, and the per-frame methods,
    which have no 3D labels)."""
    from panrecon_jax.association.associate import PER_FRAME_METHODS
    from panrecon_jax.validate import VERTEX_LABELS

    how = str(r.config.export[key])
    if how not in VERTEX_LABELS:
        raise ValueError(f"config.export.{key}: expected one of {VERTEX_LABELS}, got {how!r}")
    if how == "field" or str(r.config.association.method) in PER_FRAME_METHODS:
        return None
    from scipy.spatial import cKDTree

    from panrecon_jax.streaming import thread_count

    a = wd.load_npz(r.path("association", "vertices.npz"))
    tree = cKDTree(np.asarray(a["vertices"], np.float64))
    cls, inst = np.asarray(a["vertex_class"]), np.asarray(a["vertex_instance"])

    def label_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(points) == 0:
            return cls[:0], inst[:0]
        _, nearest = tree.query(np.asarray(points, np.float64), workers=thread_count())
        return cls[nearest], inst[nearest]

    return label_points


HEAD_INSTANCES = "instances.npz"  # export/: instances of the per-frame baselines' heads


def _instances_from_head(r, params: dict, vertices: np.ndarray, thing: np.ndarray) -> dict:
    """Params whose instance head gives the instances, and their class table, for the
    baselines without 3D association (their ids come from the head, not the association).

    linear_assignment: each slot's class is the majority semantic-head class of its mesh
    vertices. contrastive: HDBSCAN clusters of the vertices' embeddings, the head folded
    into nearest-centre scores (association/contrastive.py). Writes export/instances.npz.
    """
    from panrecon_jax.association.associate import PER_FRAME_METHODS

    method = str(r.config.association.method)
    if method not in PER_FRAME_METHODS:
        return params
    from panrecon_jax.association import contrastive, linear_assignment
    from panrecon_jax.geometry.views import query_points

    q = query_points(params, vertices, r.norm, r.config.field, labels=True)
    if method == "linear_assignment":
        cls = linear_assignment.slot_classes(q["semantic_logits"], q["instance_logits"], thing)
        wd.save_npz(r.path("export", HEAD_INSTANCES), instance_class=cls)
        r.log(f"  {int((cls > 0).sum())} instance slots in use (linear assignment)")
        return params
    a = r.config.association
    centres, cls = contrastive.cluster_embeddings(
        q["instance_logits"], np.argmax(q["semantic_logits"], -1), thing,
        min_cluster_share=float(a.contrastive_min_cluster),
        max_points=int(a.contrastive_max_points), seed=int(r.config.seed))
    wd.save_npz(r.path("export", HEAD_INSTANCES), instance_class=cls, centres=centres)
    r.log(f"  {centres.shape[0]} HDBSCAN clusters of the instance embeddings (contrastive)")
    return _fold(params, centres)


def _fold(params: dict, centres: np.ndarray) -> dict:
    from panrecon_jax.association.contrastive import fold_centres

    return {**params, "instance": fold_centres(params["instance"], centres)}


def _final_params(r) -> dict:
    """Stage-2 params as export used them (contrastive: the head folded onto its clusters)."""
    from panrecon_jax.train import loop

    params = loop.load_params(r.config, 2, r.path("stage2"))
    if str(r.config.association.method) == "contrastive":
        params = _fold(params, wd.load_npz(r.path("export", HEAD_INSTANCES))["centres"])
    return params


def _instance_class(r) -> np.ndarray | None:
    """int [N + 1]: the association's class of every global id, if outputs are fused by it
    (the per-frame baselines: the table export derived from their head, _instances_from_head)."""
    if not bool(r.config.export.consistent_panoptic):
        return None
    from panrecon_jax.association.associate import PER_FRAME_METHODS

    if str(r.config.association.method) in PER_FRAME_METHODS:
        return np.asarray(wd.load_npz(r.path("export", HEAD_INSTANCES))["instance_class"])
    v = wd.load_npz(r.path("association", "vertices.npz"))
    cls = np.asarray(v["instance_class"])
    if "instance_parent" in v:  # split ids (3D labels only) are no slots of the field's head
        parent = np.asarray(v["instance_parent"])
        cls = cls[:int((parent == np.arange(parent.size)).sum())]
    return cls


def _depth_range(scene) -> tuple[float, float]:
    d = np.asarray(scene.depth[:], np.float32)
    v = d[d > 0]
    return (float(np.percentile(v, 1)), float(np.percentile(v, 99))) if v.size else (0.1, 10.0)


# ---- eval -------------------------------------------------------------------------------
def _view_predictions(r, params, test, thing: np.ndarray, mesh=None) -> list[dict]:
    """Per view 'rgb', 'semantic', 'instance' from the final field, as config.eval.render.

    Surface renders reuse the export's render of a view where it wrote one (the held-out
    path views); other views (off-path) are traced here. Every view's labels lose their
    segments below config.export.min_segment_share, as the export's renders do (idempotent,
    so a render the export wrote before the key existed is scored as one written now).
    mesh: the exported mesh (trimesh), the traced views' TraceGuide as in the export.
    """
    from panrecon_jax.export.renders import RENDER_THREADS
    from panrecon_jax.geometry.views import drop_small_segments, label_images, surface_render_fn
    from panrecon_jax.streaming import threaded_map

    share = float(r.config.export.min_segment_share)
    how = str(r.config.eval.render)
    if how == "volume":
        ic = _instance_class(r)
        return [label_images(params, test.K[i], test.c2w[i], test.height, test.width, r.norm,
                             r.config.field, thing, instance_class=ic, min_segment_share=share)
                for i in range(test.num_frames)]
    if how != "surface":
        raise ValueError(f"config.eval.render: expected 'surface' or 'volume', got {how!r}")
    written = [_read_test_render(r.path("export", "renders"), name, test.height, test.width)
               for name in test.names]
    # views the export skipped, scaled, or whose files were removed: traced here, two at a
    # time (RENDER_THREADS), each put back in its place
    todo = [i for i, pred in enumerate(written) if pred is None]
    traced = (pred for pred in ())
    if todo:
        render_fn = surface_render_fn(
            params, r.norm, r.config.field, thing, instance_class=_instance_class(r),
            guide=None if mesh is None else _trace_guide(r, mesh.vertices, mesh.faces),
            point_labels=_association_point_labels(r))
        traced = threaded_map(lambda j: render_fn(test.K[todo[j]], test.c2w[todo[j]],
                                                  test.height, test.width),
                              len(todo), workers=RENDER_THREADS)
    out = []
    with contextlib.closing(traced):  # an error here cancels the traces not yet started
        for pred in tqdm(written, desc="eval views", leave=False):
            pred = next(traced) if pred is None else pred
            if "semantic" in pred:
                pred["semantic"], pred["instance"] = drop_small_segments(
                    pred["semantic"], pred["instance"], thing, share)
            out.append(pred)
    return out


def _read_test_render(folder, name: str, height: int, width: int) -> dict | None:
    """The export's full-size render of test view `name` (None if missing or another size)."""
    paths = {k: folder / f"{name}_{k}.png" for k in ("rgb", "semantic_id", "instance_id")}
    if not all(p.is_file() for p in paths.values()):
        return None
    img = {k: wd.read_image(p, unchanged=k != "rgb") for k, p in paths.items()}
    if any(a.shape[:2] != (height, width) for a in img.values()):
        return None
    return {"rgb": img["rgb"].astype(np.float32) / 255.0,
            "semantic": img["semantic_id"].astype(np.int32),
            "instance": img["instance_id"].astype(np.int32)}


VIEW_KEYS = ("pq_s", "sq", "rq", "miou", "macc", "mcov", "mwcov")  # 2D scores of a view set
CLASS_MCOV = "mcov_class_"  # + class name: the path views' mCov over that class's instances
PERCENT_KEYS = (*VIEW_KEYS, *(f"offpath_{k}" for k in VIEW_KEYS), "mesh_miou", "mesh_mcov")


def class_key(classes, class_id: int) -> str:
    """metrics.json key of a class's mCov (spaces in the name become underscores)."""
    if not 1 <= class_id <= len(classes.names):
        raise ValueError(f"class id {class_id} is not a class of the registry (1.."
                         f"{len(classes.names)})")
    return CLASS_MCOV + str(classes.names[class_id - 1]).replace(" ", "_")


def _view_scores(r, preds: list[dict], views, protocol: str) -> tuple[dict, tuple]:
    """PQ^s / mIoU / mCov (fractions) of predicted views against their GT, and the GT.

    mCov is the standard one: IoU over all pixels of the predicted instance, so a
    prediction that spills onto stuff or void pays for it (docs/metrics.md).
    """
    from panrecon_jax.evaluation.instance import coverage, coverage_by_class
    from panrecon_jax.evaluation.panoptic import panoptic_quality
    from panrecon_jax.evaluation.semantic import semantic_metrics

    thing = r.classes.thing_mask()
    remap = r.classes.remap_table(views.classes)
    pred_sem = np.stack([p["semantic"] for p in preds])
    pred_ins = np.stack([p["instance"] for p in preds])
    gt_sem = remap[np.asarray(views.semantic[:], np.int64)]
    gt_ins = np.where(thing[gt_sem], np.asarray(views.instance[:], np.int64), 0)
    pq = panoptic_quality(pred_sem, pred_ins, gt_sem, gt_ins, thing_mask=thing, protocol=protocol)
    sem = semantic_metrics(pred_sem, gt_sem, r.classes.num_classes)
    cov = coverage(pred_ins, gt_ins)
    by_class = coverage_by_class(pred_ins, gt_ins, gt_sem, cov=cov)
    for c, v in by_class.items():  # the report's per-class table shows it beside PQ
        pq["per_class"].setdefault(int(c), {})["mcov"] = v
    for c in np.flatnonzero(np.isfinite(sem["per_class_iou"])):  # the classes mIoU averages
        pq["per_class"].setdefault(int(c), {})["iou"] = float(sem["per_class_iou"][c])
    scores = dict(pq_s=pq["pq"], sq=pq["sq"], rq=pq["rq"], miou=sem["miou"], macc=sem["macc"],
                  mcov=cov["mcov"], mwcov=cov["mwcov"], pq_th=pq["pq_th"], pq_st=pq["pq_st"],
                  per_class=pq["per_class"],
                  mcov_by_class={class_key(r.classes, c): v for c, v in by_class.items()})
    return scores, (gt_sem, gt_ins)


def run_eval(r) -> None:
    """Held-out test views rendered from the final field, and the exported mesh, against GT
    (its geometry metrics stage 1's own while stage 2 kept stage 1's geometry and mesh)."""
    from panrecon_jax.evaluation.labels3d import mesh_label_metrics, observed_gt_in_run_ids
    from panrecon_jax.data.camera import up_from_cameras
    from panrecon_jax.export.meshes import read_labelled_ply
    from panrecon_jax.export.report import make_figures, write_report

    protocol = str(r.config.eval.protocol)
    thing = r.classes.thing_mask()
    params = _final_params(r)
    ply = read_labelled_ply(r.path("export", "panoptic_mesh.ply"))
    import trimesh

    mesh = trimesh.Trimesh(ply["vertices"], ply["faces"], process=False)
    method = str(r.config.association.method)
    metrics: dict = {"protocol": protocol, "render": str(r.config.eval.render),
                     "render_labels": _render_labels_of(r),
                     # gt_boxes reads GT boxes: a reference, never a method's number
                     "association_method": method + (" (REFERENCE: GT boxes)"
                                                     if method == "gt_boxes" else "")}
    details: dict = {}
    geo = _stage1_mesh_metrics(r, _stage1_geometry(r, params))  # the same mesh, if stage 2
    if geo is None:                                              # kept stage 1's geometry
        geo = _mesh_metrics(r, mesh)
    if geo is not None:
        metrics.update(geo)
    test = _test_scene(r)
    comparisons = {}
    if test.num_frames and test.has_labels:
        preds = _view_predictions(r, params, test, thing, mesh)
        scores, gt = _view_scores(r, preds, test, protocol)
        metrics.update({k: scores[k] for k in VIEW_KEYS}, **scores["mcov_by_class"])
        details.update(pq_th=scores["pq_th"], pq_st=scores["pq_st"], per_class=scores["per_class"])
        for k in range(min(3, test.num_frames)):
            comparisons[test.names[k]] = (
                {"rgb": np.asarray(test.rgb[k]), "semantic": gt[0][k], "instance": gt[1][k]},
                {"rgb": preds[k]["rgb"], "semantic": preds[k]["semantic"],
                 "instance": preds[k]["instance"]})
    # the figures (the top view rasterises the whole mesh in NumPy) beside the off-path traces
    with ThreadPoolExecutor(max_workers=1) as pool:
        figures = pool.submit(
            make_figures, r.dir, r.classes, comparisons=comparisons,
            mesh={"vertices": ply["vertices"], "faces": ply["faces"],
                  "semantic": ply["semantic"], "instance": ply["instance"]},
            up=up_from_cameras(r.scene.c2w))
        off = r.scene.offpath
        if off is not None and off.num_frames and off.has_labels:
            preds = _view_predictions(r, params, off, thing, mesh)
            scores, _ = _view_scores(r, preds, off, protocol)
            metrics.update({f"offpath_{k}": scores[k] for k in VIEW_KEYS})
        if r.scene.gt_mesh is not None and r.scene.classes is not None:
            gt_mesh = observed_gt_in_run_ids(r.scene, r.classes,
                                             margin_m=float(r.config.eval.cull_margin_m))
            lab3d = mesh_label_metrics(mesh, ply["semantic"], ply["instance"], gt_mesh,
                                       num_classes=r.classes.num_classes, thing_mask=thing,
                                       max_dist_m=float(r.config.eval.mesh_label_max_dist_m),
                                       protocol=protocol)
            metrics.update(mesh_miou=lab3d["mesh_miou"], mesh_mcov=lab3d["mesh_mcov"])
        figures = figures.result()
    timings = {s: r.stage_seconds(s) for s in ("perception", "stage1", "association", "stage2",
                                               "export") if r.stage_seconds(s) is not None}
    report_metrics = {("pq" if k == "pq_s" else k): v for k, v in metrics.items()
                      if not k.startswith(CLASS_MCOV)}  # in its per-class table (details)
    write_report(r.dir, {**report_metrics, **details}, timings, protocol=protocol,
                 figures=figures, classes=r.classes, title=f"panrecon_jax: {r.config.name}")
    out = {k: (100.0 * float(v) if k in PERCENT_KEYS or k.startswith(CLASS_MCOV) else v)
           for k, v in metrics.items()}
    wd.write_json(r.path("eval", "metrics.json"), out)
    r.log("  " + ", ".join(f"{k} {v:.2f}" for k, v in out.items() if isinstance(v, float)))
