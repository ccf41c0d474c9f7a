"""Association quality: graph vs tracking on a synthetic scene with `realistic` perception.

Run:  python experiments/association_quality.py --config configs/synthetic_room.py
      python experiments/association_quality.py --config configs/synthetic_street.py --json
      python experiments/association_quality.py --mesh stage1 --workdir runs/synthetic_room

Measures, on the training frames of the scene (config.data.test_every holds out the rest, as the
pipeline's stage 1 and association do): 3D mCov / mWCov of the per-vertex instances against
the labels of the GT vertices some frame saw (labels moved to them by nearest vertex:
evaluation.labels3d, as the eval stage scores meshes); scene-level PQ^s of the associated 2D
instance maps with the corrected semantics against GT (config.eval.protocol); semantic mIoU
of the 2D labels before and after the class-vote correction, pooled over the frames
(miou_before / miou_after) and per frame as perception.quality.frame_quality averages it
(raw_frame_miou / frame_miou_after). --json prints {"graph": {mcov, mwcov, pq_s},
"tracking": {...}, "miou_before", "miou_after", "raw_frame_miou", "frame_miou_after"} (mCov
as fractions, the rest in percent); --methods graph skips the tracker.
Meshes: `gt` is the part of the GT mesh some frame sees, with `--noise_mm` of vertex noise (a
stand-in for a reconstruction: observed surfaces only, rough normals);
`stage1` is the stage-1 mesh of a pipeline workdir (run with pipeline.stop_after=stage1
first if it is missing). Target on the room: graph mCov >= 0.75, >= 0.10 above tracking.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from panrecon_jax.association import associate  # noqa: E402
from panrecon_jax.config import class_registry, load_config  # noqa: E402
from panrecon_jax.data.synthetic import make_synthetic_scene  # noqa: E402
from panrecon_jax.evaluation.labels3d import mesh_label_metrics, observed_gt_in_run_ids  # noqa: E402
from panrecon_jax.evaluation.panoptic import panoptic_quality  # noqa: E402
from panrecon_jax.evaluation.semantic import semantic_metrics  # noqa: E402
from panrecon_jax.perception.quality import frame_quality, simulated_quality  # noqa: E402


def stand_in_mesh(scene, noise_mm: float, seed: int, tol: float = 0.05):
    """The observed part of the GT mesh with Gaussian vertex noise: a stand-in for a
    reconstruction (which has only surfaces some frame saw, and rough normals)."""
    import trimesh

    from panrecon_jax.association import visibility

    gt = scene.gt_mesh
    v = np.asarray(gt.vertices, np.float64)
    cols = visibility.columns(v)
    seen = np.zeros(len(v), bool)
    for f in range(scene.num_frames):
        idx, _, _ = visibility.seen_vertices(cols, scene.K[f], scene.eval_c2w[f],
                                             scene.eval_depth(f), tol=tol)  # GT side: exact
        seen[idx] = True
    faces = np.asarray(gt.faces)
    faces = faces[seen[faces].all(axis=1)]
    rng = np.random.default_rng(seed)
    mesh = trimesh.Trimesh(v + rng.normal(0.0, noise_mm * 1e-3, v.shape), faces, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def stage1_mesh(config, workdir: str):
    """The stage-1 mesh of `workdir`, running the pipeline up to stage 1 if it is missing."""
    from panrecon_jax import pipeline
    from panrecon_jax.geometry.mesh import load_mesh_ply

    path = Path(workdir) / "stage1" / "mesh.ply"
    if not path.is_file():
        cfg = config.copy_and_resolve_references()
        cfg.workdir = workdir
        cfg.pipeline.stop_after = "stage1"
        pipeline.run(cfg)
    return load_mesh_ply(path)


def hole_depth(config, scene, depth: np.ndarray, mesh) -> np.ndarray | None:
    """float32 [N, H, W] m where the sensor has holes, as the pipeline's association fills
    them (a z-buffer raster of the mesh; None below render_fallback_min_holes), so a sparse
    LiDAR street is scored as the pipeline runs it."""
    from panrecon_jax.association import visibility

    if np.mean(depth <= 0) < float(config.association.render_fallback_min_holes):
        return None
    if str(config.association.hole_depth) != "mesh":
        raise ValueError("association_quality.py fills depth holes with the mesh raster only; "
                         "run it with --set association.hole_depth=mesh")
    frame_depth = visibility.mesh_depth_frames(mesh, scene.K, scene.c2w,
                                               (scene.height, scene.width))
    return np.stack([frame_depth(i) for i in range(scene.num_frames)]).astype(np.float32)


def evaluate(config_path: str, *, mesh_kind: str = "gt", workdir: str = "",
             noise_mm: float = 2.0, overrides: dict | None = None,
             methods: tuple[str, ...] = ("graph", "tracking")) -> dict:
    """Graph and tracking association of one scene, scored (see module docstring)."""
    config = load_config(config_path, overrides)
    scene = make_synthetic_scene(config)
    scene = scene.select(scene.split(int(config.data.test_every))[0])
    registry = class_registry(config)
    thing = registry.thing_mask()
    c = registry.num_classes
    t0 = time.perf_counter()
    raw_quality, labels, truth = simulated_quality(scene, config,
                                                   str(config.perception.simulated.preset))
    gt_sem = np.stack([t[0] for t in truth])
    gt_inst = np.stack([t[1] for t in truth])
    # scored on the GT vertices some frame saw, as the eval stage does (labels3d.observed_part)
    gt_mesh = observed_gt_in_run_ids(scene, registry, margin_m=float(config.eval.cull_margin_m))
    if mesh_kind == "gt":
        mesh = stand_in_mesh(scene, noise_mm, int(config.seed),
                             float(config.association.visibility_tol_m))
    elif mesh_kind == "stage1":
        mesh = stage1_mesh(config, workdir or str(Path("runs") / config.name))
    else:
        raise ValueError(f"--mesh must be gt or stage1, got {mesh_kind!r}")
    depth = np.asarray(scene.depth[:], np.float32)
    rendered = hole_depth(config, scene, depth, mesh)
    raw_sem = np.stack([lab.semantic for lab in labels])
    protocol = str(config.eval.protocol)
    out = {"scene": config.name, "mesh": mesh_kind, "vertices": int(len(mesh.vertices)),
           "frames": len(labels), "preset": str(config.perception.simulated.preset),
           "protocol": protocol, "raw_frame_miou": 100 * raw_quality["miou"],
           "perception_s": round(time.perf_counter() - t0, 1),
           "miou_before": 100 * semantic_metrics(raw_sem, gt_sem, c)["miou"]}
    for method in methods:
        cfg = config.association.copy_and_resolve_references()
        cfg.method = method
        t0 = time.perf_counter()
        res = associate(mesh, scene.K, scene.c2w, depth, labels, registry, cfg,
                        rendered_depth=rendered)
        seconds = time.perf_counter() - t0
        m3 = mesh_label_metrics(mesh, res.vertex_class, res.vertex_instance, gt_mesh,
                                num_classes=c, thing_mask=thing, protocol=protocol)
        sem = np.stack([lab.semantic for lab in res.associated])
        inst = np.stack([lab.instance for lab in res.associated])
        pq = panoptic_quality(sem, inst, gt_sem, gt_inst, thing_mask=thing, protocol=protocol)
        out[method] = {"mcov": m3["mesh_mcov"], "mwcov": 100 * m3["mesh_mwcov"],
                       "pq_s": 100 * pq["pq"], "miou_corrected": 100 * semantic_metrics(
                           sem, gt_sem, c)["miou"],
                       "frame_miou_corrected": 100 * frame_quality(
                           res.associated, gt_sem, gt_inst, registry)["miou"],
                       "instances": res.num_instances,
                       "seconds": round(seconds, 2)}
    out["miou_after"] = out["graph"]["miou_corrected"]
    out["frame_miou_after"] = out["graph"]["frame_miou_corrected"]
    return out


def table(r: dict) -> str:
    rows = [f"{r['scene']} ({r['frames']} frames, {r['preset']} perception, mesh {r['mesh']} "
            f"{r['vertices']} vertices, PQ protocol {r['protocol']})",
            "method     mCov   mWCov%  PQ^s%  mIoU%  instances  seconds",
            f"raw 2D        -       -      -  {r['miou_before']:5.1f}          -        -"]
    for m in ("graph", "tracking"):
        if m not in r:
            continue
        x = r[m]
        rows.append(f"{m:<9} {x['mcov']:.3f}  {x['mwcov']:6.1f} {x['pq_s']:6.1f} "
                    f"{x['miou_corrected']:6.1f} {x['instances']:10d} {x['seconds']:8.1f}")
    rows.append(f"correction: mIoU {r['miou_before']:.1f} -> {r['miou_after']:.1f} "
                f"({r['miou_after'] - r['miou_before']:+.1f}), per-frame mIoU "
                f"{r['raw_frame_miou']:.1f} -> {r['frame_miou_after']:.1f}"
                + (f"; graph mCov - tracking mCov = {r['graph']['mcov'] - r['tracking']['mcov']:+.3f}"
                   if "tracking" in r else ""))
    return "\n".join(rows)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "synthetic_room.py"))
    p.add_argument("--mesh", default="gt", choices=("gt", "stage1"))
    p.add_argument("--workdir", default="", help="pipeline workdir for --mesh stage1")
    p.add_argument("--noise_mm", type=float, default=2.0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. association.fh_k=0.05 (value parsed as JSON)")
    p.add_argument("--methods", default="graph,tracking",
                   help="comma-separated association methods to score (graph first)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    methods = tuple(m for m in a.methods.split(",") if m)
    if not methods or methods[0] != "graph" or not set(methods) <= {"graph", "tracking"}:
        raise SystemExit(f"--methods must be graph[,tracking], got {a.methods!r}")
    overrides = {}
    for item in a.set:
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    r = evaluate(a.config, mesh_kind=a.mesh, workdir=a.workdir, noise_mm=a.noise_mm,
                 overrides=overrides, methods=methods)
    if a.json:
        print(json.dumps({**{m: {k: r[m][k] for k in ("mcov", "mwcov", "pq_s")} for m in methods},
                          **{k: r[k] for k in ("miou_before", "miou_after", "raw_frame_miou",
                                               "frame_miou_after")}}))
    else:
        print(table(r))


if __name__ == "__main__":
    main()
