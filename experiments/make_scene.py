"""Writes a synthetic scene to disk: 7-Scenes layout with labels and GT mesh, plus a preview.

  python experiments/make_scene.py --config configs/synthetic_room.py --out /tmp/room
  python experiments/make_scene.py --config configs/synthetic_street.py --out /tmp/street \\
      --config.data.synthetic.street_depth=lidar

Gives DIR/frame-XXXXXX.{color.png,depth.png,pose.txt,semantic.png,instance.png},
camera-intrinsics.txt, classes.json, gt_mesh.ply and DIR/preview.png (rgb | depth |
semantic | instance). Load it back with --config configs/sevenscenes.py
--config.data.path=DIR --config.data.depth_scale=<the printed scale>.
"""

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/synthetic_room.py", "Experiment config file (configs/*.py[:arg]).",
    lock_config=True)
_OUT = flags.DEFINE_string("out", None, "Output folder.", required=True)
_PREVIEW_FRAMES = flags.DEFINE_integer("preview_frames", 4, "Frames in preview.png.")
_DEPTH_SCALE = flags.DEFINE_float(
    "depth_scale", 0.0, "Depth PNG units per metre (0: config.data.depth_scale indoors, 500 "
    "outdoors so 80 m fits uint16).")


def main(argv):
    del argv
    from panrecon_jax.data.sevenscenes import save_sevenscenes
    from panrecon_jax.data.synthetic import make_synthetic_scene, preview
    from panrecon_jax.workdir import write_png

    config = _CONFIG.value
    start = time.perf_counter()
    scene = make_synthetic_scene(config)
    made = time.perf_counter() - start
    scale = _DEPTH_SCALE.value or (500.0 if scene.outdoor else float(config.data.depth_scale))
    out = save_sevenscenes(scene, _OUT.value, depth_scale=scale)
    write_png(out / "preview.png", preview(scene, _PREVIEW_FRAMES.value))
    mesh = scene.gt_mesh
    print(f"{scene.name}: {scene.num_frames} frames {scene.width}x{scene.height} in {made:.1f} s, "
          f"GT mesh {len(mesh.vertices)} vertices / {len(mesh.faces)} faces, "
          f"{int(mesh.vertex_attributes['instance'].max())} instances")
    print(f"wrote {out} (depth PNG scale {scale:g} units/m) and {out / 'preview.png'}")


if __name__ == "__main__":
    app.run(main)
