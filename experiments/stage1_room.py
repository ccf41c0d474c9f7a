"""Stage 1 alone on a synthetic scene: train time and mesh quality against the GT mesh.

Run:  python experiments/stage1_room.py [--config configs/synthetic_room.py] [--workdir DIR]
          [--config.train.steps=600 ...]
Prints JSON: train_s, steps, rays/s, mesh Acc / Comp / Chamfer-L1 (cm) and F-score@5cm
(evaluation/mesh.py, culled to what the training cameras observe). Target on the default
room (100 frames 320x240): <= 4 min of training, Chamfer-L1 <= 2.0 cm, F-score >= 0.95.
"""

import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", "configs/synthetic_room.py",
                                          "Experiment config file.", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "", "Stage folder (default: a fresh temp dir).")


def main(argv):
    del argv
    import jax
    import numpy as np

    from panrecon_jax.data.scene import SceneNorm
    from panrecon_jax.data.synthetic import make_synthetic_scene
    from panrecon_jax.evaluation.mesh import mesh_metrics
    from panrecon_jax.field.model import FieldSpec, sdf
    from panrecon_jax.geometry.mesh import extract_mesh
    from panrecon_jax.train.batcher import TrainData
    from panrecon_jax.train.loop import train

    config = _CONFIG.value
    scene = make_synthetic_scene(config)
    train_idx, _ = scene.split(int(config.data.test_every))
    norm = scene.normalization(trim=float(config.data.box_trim_percent))
    data = TrainData.from_scene(scene, train_idx)
    workdir = _WORKDIR.value or tempfile.mkdtemp(prefix="stage1_")
    t0 = time.perf_counter()
    params = train(config, 1, data, norm, workdir)
    train_s = time.perf_counter() - t0
    spec = FieldSpec.from_config(config.field)
    sdf_fn = jax.jit(lambda p, x: sdf(p, x, spec))
    # The depth box has the room's walls ON its faces; marching cubes needs the SDF's sign
    # change inside the grid, so the extraction box is padded by 3% (the field's own box is
    # 10% larger, so the padded grid still lies inside it).
    pad = 0.03 * float((norm.bounds_max - norm.bounds_min).max())
    mesh_norm = SceneNorm(norm.center, norm.scale, norm.bounds_min - pad, norm.bounds_max + pad)
    t1 = time.perf_counter()
    mesh = extract_mesh(sdf_fn, mesh_norm, resolution=int(config.geometry.mesh_resolution),
                        chunk=int(config.geometry.chunk),
                        min_fragment_frac=float(config.geometry.min_fragment_frac), params=params)
    mesh_s = time.perf_counter() - t1
    m = mesh_metrics(mesh, scene.gt_mesh, K=scene.K[train_idx], c2w=scene.eval_c2w[train_idx],
                     depth=lambda k: scene.eval_depth(int(train_idx[k])),  # exact: GT side
                     n_samples=int(config.eval.mesh_samples),
                     threshold_m=float(config.eval.fscore_threshold_m))
    rec = [json.loads(x) for x in open(os.path.join(workdir, "metrics.jsonl"))]
    print(json.dumps({"train_s": train_s, "mesh_s": mesh_s, "workdir": workdir,
                      "steps": rec[-1]["step"] if rec else 0,
                      "rays_per_s": float(np.median([r["rays_per_s"] for r in rec])) if rec else 0,
                      "final_loss": rec[-1]["loss"] if rec else None, **m}, indent=2))


if __name__ == "__main__":
    app.run(main)
