"""Stage-1 geometry on held-out poses: median |rendered - observed| depth on valid pixels.

  python experiments/heldout_depth.py --config configs/sevenscenes.py --workdir runs/redkitchen
  (trains stage 1 there first if needed; every data.test_every-th frame is held out)

Prints JSON: median / mean absolute depth error (cm) over the held-out frames' valid pixels,
the per-frame medians, and the stage-1 mesh's fragments (pieces, largest share of faces).
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from panrecon_jax.allocator import reexec_with_fast_malloc  # noqa: E402

if __name__ == "__main__":
    reexec_with_fast_malloc()

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", "configs/sevenscenes.py", "Config file.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "", "Run folder (default runs/<config name>).")
_SCALE = flags.DEFINE_float("render_scale", 0.5, "Render held-out views at this image scale.")


def main(argv):
    del argv
    from panrecon_jax import pipeline
    from panrecon_jax.export.renders import scaled_camera
    from panrecon_jax.field.model import render_image
    from panrecon_jax.geometry.mesh import load_mesh_ply
    from panrecon_jax.train import loop

    config = _CONFIG.value
    if _WORKDIR.value:
        config.workdir = _WORKDIR.value
    config.pipeline.stop_after = "stage1"
    pipeline.run(config)
    run = pipeline.Run(config)
    params = loop.load_params(config, 1, run.path("stage1"))
    test = run.scene.select(run.split[1])
    errors, per_frame = [], {}
    for i in range(test.num_frames):
        K, h, w = scaled_camera(test.K[i], test.height, test.width, _SCALE.value)
        pred = render_image(params, K, test.c2w[i], h, w, run.norm, config.field)["depth"]
        obs = test.eval_depth(i)  # exact depth where the sensor is simulated
        ys = np.clip(np.round((np.arange(h) + 0.5) / _SCALE.value - 0.5).astype(int), 0,
                     test.height - 1)
        xs = np.clip(np.round((np.arange(w) + 0.5) / _SCALE.value - 0.5).astype(int), 0,
                     test.width - 1)
        obs = obs[np.ix_(ys, xs)]
        valid = obs > 0
        err = np.abs(pred[valid] - obs[valid])
        errors.append(err)
        per_frame[test.names[i]] = float(np.median(err) * 100)
    err = np.concatenate(errors)
    mesh = load_mesh_ply(run.path("stage1", "mesh.ply"))
    pieces = trimesh.graph.connected_component_labels(mesh.face_adjacency, len(mesh.faces))
    sizes = np.sort(np.bincount(pieces))[::-1]
    out = {"heldout_frames": test.num_frames, "render_scale": _SCALE.value,
           "median_abs_depth_err_cm": float(np.median(err) * 100),
           "mean_abs_depth_err_cm": float(np.mean(err) * 100),
           "per_frame_median_cm": per_frame,
           "mesh_vertices": int(len(mesh.vertices)), "mesh_pieces": int(len(sizes)),
           "largest_piece_face_share": float(sizes[0] / sizes.sum()),
           "pieces_over_1pct": int((sizes > 0.01 * sizes.sum()).sum())}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    app.run(main)
