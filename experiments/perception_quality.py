"""Frame-level quality of the simulated Grounded-SAM presets: mIoU, mAcc, PQ in percent.

  python experiments/perception_quality.py [--config configs/synthetic_room.py] [--json]

Scores the raw per-frame labels of each preset (easy, realistic, hard) against the scene's
ground truth, frame by frame (protocol: panrecon_jax/perception/quality.py), prints a
Markdown table (or with --json one object {preset: {"miou", "macc", "pq"}}), and writes
overlays (rgb | GT | labels) of a few frames to --out/<preset>/.
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/synthetic_room.py", "Experiment config file (configs/*.py[:arg]).",
    lock_config=True)
_JSON = flags.DEFINE_bool("json", False, "Print one JSON object instead of a table.")
_OUT = flags.DEFINE_string("out", "runs/perception_quality", "Folder for the overlay PNGs.")
_OVERLAYS = flags.DEFINE_integer("overlays", 4, "Frames (evenly spaced) with an overlay.")


def main(argv):
    del argv
    from panrecon_jax.config import class_registry
    from panrecon_jax.data.load import load_scene
    from panrecon_jax.perception.labels import FrameLabels
    from panrecon_jax.perception.overlay import overlay
    from panrecon_jax.perception.quality import simulated_quality
    from panrecon_jax.perception.simulated_masks import PRESETS
    from panrecon_jax.workdir import write_png

    config = _CONFIG.value
    scene = load_scene(config)
    registry = class_registry(config)
    shown = np.unique(np.linspace(0, scene.num_frames - 1, _OVERLAYS.value).round().astype(int))
    results = {}
    for preset in PRESETS:
        quality, labels, truth = simulated_quality(scene, config, preset)
        results[preset] = {k: round(100 * quality[k], 1)
                           for k in ("miou", "macc", "pq", "miou_pooled", "macc_pooled")}
        for i in shown:
            sem, inst = truth[i]
            inst = np.where(registry.thing_mask()[sem], inst, 0)
            ids, inst = np.unique(inst, return_inverse=True)
            gt = FrameLabels(sem, inst.reshape(sem.shape), np.zeros(len(ids)), np.zeros(len(ids)))
            rgb = np.asarray(scene.rgb[i])
            write_png(os.path.join(_OUT.value, preset, f"{scene.names[i]}.png"), np.concatenate(
                [rgb, overlay(rgb, gt, registry), overlay(rgb, labels[i], registry)], 1))
    if _JSON.value:
        print(json.dumps({p: {k: r[k] for k in ("miou", "macc", "pq")}
                          for p, r in results.items()}))
        return
    print(f"Simulated Grounded-SAM on {scene.name} ({scene.num_frames} frames, "
          f"{scene.height}x{scene.width}), raw per-frame labels vs GT, frame-averaged:\n")
    print("| preset | mIoU | mAcc | PQ | mIoU (pooled) | mAcc (pooled) |")
    print("|---|---|---|---|---|---|")
    for p, r in results.items():
        print(f"| {p} | {r['miou']:.1f} | {r['macc']:.1f} | {r['pq']:.1f} | "
              f"{r['miou_pooled']:.1f} | {r['macc_pooled']:.1f} |")


if __name__ == "__main__":
    app.run(main)
