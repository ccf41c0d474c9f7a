"""Exercise the export stage on the synthetic room's ground truth and time each writer.

  python experiments/export_demo.py --workdir /tmp/export_demo [--frames 16 --size 120x160]

The "prediction" is the analytic ray caster of the room (a perfect field): the labelled GT
mesh is exported, test views and a smooth path are rendered, and the report compares the
frames with those renders, so every 2D metric must come out 100.00 (a plumbing check, not a
result). Prints the seconds of every step; the files land under <workdir>/export and /eval.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import ml_collections  # noqa: E402
import numpy as np  # noqa: E402

from panrecon_jax.data import primitives as prim, raycast, synthetic_room  # noqa: E402
from panrecon_jax.data.classes import ClassRegistry  # noqa: E402
from panrecon_jax.evaluation.instance import coverage  # noqa: E402
from panrecon_jax.evaluation.panoptic import panoptic_quality  # noqa: E402
from panrecon_jax.evaluation.semantic import semantic_metrics  # noqa: E402
from panrecon_jax.data.camera import up_from_cameras  # noqa: E402
from panrecon_jax.export import report, stage  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", default="120x160", help="HxW of the frames")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--path_frames", type=int, default=8)
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    timings = {}

    t0 = time.perf_counter()
    cfg = ml_collections.ConfigDict(dict(num_frames=args.frames, height=h, width=w,
                                         fov_deg=70.0, mesh_subdivisions=2,
                                         offpath_frames=0))
    scene = synthetic_room.make_room(cfg, seed=args.seed)
    # make_room draws the parts first from the same seed: rebuild them for the ray caster.
    parts = prim.PartSet.pack(synthetic_room.room_parts(
        ClassRegistry.from_specs(synthetic_room.ROOM_CLASSES), np.random.default_rng(args.seed)))
    timings["scene"] = time.perf_counter() - t0

    def render_fn(K, c2w, height, width):
        frame = raycast.render_frame(parts, K, c2w, height, width)
        return {"rgb": frame.rgb / 255.0, "depth": frame.depth,
                "semantic": frame.semantic.astype(np.int32),
                "instance": frame.instance.astype(np.int32)}

    mesh = scene.gt_mesh
    labelled = {"vertices": np.asarray(mesh.vertices), "faces": np.asarray(mesh.faces),
                "semantic": np.asarray(mesh.vertex_attributes["semantic"]).astype(np.int64),
                "instance": np.asarray(mesh.vertex_attributes["instance"]).astype(np.int64)}
    test = np.arange(0, len(scene.c2w), 4)
    export_cfg = ml_collections.ConfigDict(dict(render_scale=1.0, path_frames=args.path_frames,
                                                glb=True))
    up = up_from_cameras(scene.c2w)
    t0 = time.perf_counter()
    summary = stage.write_exports(
        args.workdir, scene.classes, export_cfg, mesh=labelled, render_fn=render_fn,
        views={"K": scene.K[test], "c2w": scene.c2w[test], "height": h, "width": w,
               "names": [scene.names[i] for i in test], "depth_range": (0.0, 6.0)}, up=up)
    timings["export"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    preds = [render_fn(scene.K[i], scene.c2w[i], h, w) for i in test]
    pred_sem = np.stack([p["semantic"] for p in preds])
    pred_ins = np.stack([p["instance"] for p in preds])
    gt_sem, gt_ins = scene.semantic[test].astype(np.int64), scene.instance[test].astype(np.int64)
    thing = scene.classes.thing_mask()
    metrics = {"panoptic": panoptic_quality(pred_sem, pred_ins, gt_sem, gt_ins, thing_mask=thing),
               "semantic": semantic_metrics(pred_sem, gt_sem, scene.classes.num_classes),
               "instance": coverage(pred_ins, gt_ins, gt_valid=thing[gt_sem])}
    timings["evaluate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    comparisons = {scene.names[i]: ({"rgb": scene.rgb[i], "semantic": gt_sem[k],
                                     "instance": gt_ins[k]}, preds[k])
                   for k, i in enumerate(test[:3])}
    figs = report.make_figures(args.workdir, scene.classes, comparisons=comparisons,
                               mesh=labelled, up=up)
    timings["figures"] = time.perf_counter() - t0
    path = report.write_report(args.workdir, metrics, timings, protocol="panoptic_lifting",
                               figures=figs, classes=scene.classes,
                               title="Export demo: synthetic room, ray-cast GT as prediction")
    print(f"mesh: {len(labelled['vertices'])} vertices, {len(labelled['faces'])} faces; "
          f"{len(test)} test views + {args.path_frames} path views at {h}x{w}")
    for name, s in {**summary["seconds"], **timings}.items():
        print(f"  {name:14s} {s:7.2f} s")
    print(f"report: {path}")


if __name__ == "__main__":
    main()
