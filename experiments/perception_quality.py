"""Frame-level quality of the simulated Grounded-SAM presets: mIoU, mAcc, PQ, mCov in percent.

  python experiments/perception_quality.py [--config configs/synthetic_room.py] [--seeds 0,1,2]
      [--config.perception.simulated.persistence=0.5] [--json]

Scores the raw per-frame labels of each preset (easy, realistic, hard) against the scene's
ground truth, frame by frame (protocol: panrecon_jax/perception/quality.py), for each seed
(config.seed: the scene and the mask model's draws), and prints a Markdown table of the
mean ± std over the seeds (or with --json one object {preset: {metric: [per seed]}}). Writes
overlays (rgb | GT | labels) of a few frames of the first seed to --out/<preset>/.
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
_SEEDS = flags.DEFINE_list("seeds", ["0", "1", "2"], "Seeds (config.seed) to average over.")
_JSON = flags.DEFINE_bool("json", False, "Print one JSON object instead of a table.")
_OUT = flags.DEFINE_string("out", "runs/perception_quality", "Folder for the overlay PNGs.")
_OVERLAYS = flags.DEFINE_integer("overlays", 4, "Frames (evenly spaced) with an overlay.")
METRICS = ("miou", "macc", "pq", "miou_pooled", "macc_pooled", "mcov")


def write_overlays(scene, registry, preset: str, labels, truth) -> None:
    """rgb | GT | labels of a few evenly spaced frames, to --out/<preset>/<frame>.png."""
    from panrecon_jax.perception.labels import FrameLabels
    from panrecon_jax.perception.overlay import overlay
    from panrecon_jax.workdir import write_png

    if _OVERLAYS.value <= 0:
        return
    shown = np.unique(np.linspace(0, scene.num_frames - 1, _OVERLAYS.value).round().astype(int))
    for i in shown:
        sem, inst = truth[i]
        inst = np.where(registry.thing_mask()[sem], inst, 0)
        ids, inst = np.unique(inst, return_inverse=True)
        gt = FrameLabels(sem, inst.reshape(sem.shape), np.zeros(len(ids)), np.zeros(len(ids)))
        rgb = np.asarray(scene.rgb[i])
        write_png(os.path.join(_OUT.value, preset, f"{scene.names[i]}.png"), np.concatenate(
            [rgb, overlay(rgb, gt, registry), overlay(rgb, labels[i], registry)], 1))


def main(argv):
    del argv
    from panrecon_jax.config import class_registry
    from panrecon_jax.data.load import load_scene
    from panrecon_jax.perception.quality import simulated_quality
    from panrecon_jax.perception.simulated_masks import PRESETS

    base = _CONFIG.value
    seeds = [int(s) for s in _SEEDS.value]
    results = {p: {k: [] for k in METRICS} for p in PRESETS}
    for n, seed in enumerate(seeds):
        config = base.copy_and_resolve_references()
        config.seed = seed
        scene = load_scene(config)
        registry = class_registry(config)
        for preset in PRESETS:
            quality, labels, truth = simulated_quality(scene, config, preset)
            for k in METRICS:
                results[preset][k].append(round(100 * quality[k], 1))
            if n == 0:
                write_overlays(scene, registry, preset, labels, truth)
    if _JSON.value:
        print(json.dumps(results))
        return
    persistence = base.perception.simulated.persistence
    print(f"Simulated Grounded-SAM on {scene.name} ({scene.num_frames} frames, "
          f"{scene.height}x{scene.width}), persistence {persistence}, raw per-frame labels vs "
          f"GT, frame-averaged, mean ± std over seeds {','.join(map(str, seeds))}:\n")
    print("| preset | persistence | mIoU | mAcc | PQ | mIoU (pooled) | mCov (things) | "
          "per-seed mIoU |")
    print("|---|---|---|---|---|---|---|---|")
    for p, r in results.items():
        cells = " | ".join(f"{np.mean(r[k]):.1f} ± {np.std(r[k]):.1f}"
                           for k in ("miou", "macc", "pq", "miou_pooled", "mcov"))
        print(f"| {p} | {persistence} | {cells} | {', '.join(f'{v:.1f}' for v in r['miou'])} |")


if __name__ == "__main__":
    app.run(main)
