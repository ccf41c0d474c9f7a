"""Label propagation vs nearest-known-label filling with one class hidden in half the room.

  python experiments/label_propagation.py [--config configs/label_propagation.py] [--json]
  python experiments/label_propagation.py --config.field.semantic_feature_grad=0.0  # detached v
  python experiments/label_propagation.py --config.perception.features.backend=oracle  # GT!

Trains stage 2 on the synthetic room's GT labels with chairs unknown in every frame in the
east half of the room, then scores, on that half's pixels of the training views, the field's
rendered semantic argmax against filling each unknown pixel with the label of the nearest
labelled 3D point (panrecon_jax/propagation.py). Prints a table, or one JSON object.
Features are the perception stage's (config.perception.features.backend): the default
`simulated` is the pixel-only DINOv2 stand-in; `--config.perception.features.backend=oracle`
makes them from the GT labels (an ORACLE upper bound, flagged in the output). The class
loss's gradient share into the distilled feature is field.semantic_feature_grad (1 = the
paper's co-supervision). Measured (configs/label_propagation.py: seed-drawn room of seed 0,
48 frames of 160x120, patch 7, --stride 2; `--json`, on a loaded shared 2-core machine, about
3 min each; hidden-chair accuracy / chair IoU / region accuracy in %):
  nearest-known-label filling                                  37.5 / 37.5 / 96.8
  pixel stand-in (simulated)   semantic_feature_grad 0         10.3 /  9.8 / 78.6
                                                     1 (paper) 34.8 / 33.5 / 94.8
  ORACLE (reads GT labels)                           0         78.5 / 74.3 / 96.4
                                                     1         70.7 / 68.0 / 96.6
On oracle features, whose tokens encode the GT class, detaching v propagates best; on the
pixel stand-in the detached classifier fails (v holds too little class information) and the
co-supervised field finds about as many hidden chairs as nearest-known filling, not more.
(Before this room was seed-drawn, on a fixed layout whose east-half chairs stood far from
every labelled one, nearest-known filling found 12%.)
"""

import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/label_propagation.py", "Experiment config file (configs/*.py[:arg]).",
    lock_config=True)
_JSON = flags.DEFINE_bool("json", False, "Print one JSON object instead of a table.")
_WORKDIR = flags.DEFINE_string("workdir", "", "Folder for the checkpoints (default: a temp dir).")
_PATCH = flags.DEFINE_integer("patch", 0, "Stand-in DINOv2 patch in pixels (0: 14 scaled to a "
                              "320 px wide frame, the base config's).")
_STRIDE = flags.DEFINE_integer("stride", 2, "Score every k-th row and column of the views.")
_CLASS = flags.DEFINE_string("hidden_class", "chair", "The thing class hidden in the region.")
_AXIS = flags.DEFINE_integer("axis", 0, "World axis of the region (beyond the GT box centre).")


def main(argv):
    del argv
    from panrecon_jax.data.synthetic import make_synthetic_scene
    from panrecon_jax.perception.simulated_features import DINO_PATCH
    from panrecon_jax.propagation import HiddenRegion, compare_propagation

    config = _CONFIG.value
    patch = _PATCH.value or max(1, round(DINO_PATCH * int(config.data.synthetic.width) / 320))
    scene = make_synthetic_scene(config)
    region = HiddenRegion(_CLASS.value, _AXIS.value)
    with tempfile.TemporaryDirectory() as tmp:
        result = compare_propagation(config, scene, _WORKDIR.value or tmp, region=region,
                                     patch=patch, stride=_STRIDE.value, progress=not _JSON.value)
    backend = str(config.perception.features.backend)
    result["setting"] = {"features_backend": backend, "frames": scene.num_frames,
                         "size": [scene.width, scene.height],
                         "patch": patch, "stride": _STRIDE.value, "hidden_class": region.class_name,
                         "threshold_m": region.threshold(scene),
                         "semantic_feature_grad": float(config.field.semantic_feature_grad),
                         "stage2_steps": int(config.train.stage2_steps),
                         "stage2_init": str(config.train.stage2_init)}
    if _JSON.value:
        print(json.dumps(result))
        return
    print(f"features: {backend}" + (" (ORACLE: made from the GT labels, not a benchmark)"
                                    if result["features"]["reads_ground_truth"] else ""))
    print(f"{region.class_name} hidden where world axis {region.axis} > "
          f"{result['setting']['threshold_m']:.2f} m; {result['pixels']['hidden']} hidden of "
          f"{result['pixels']['evaluated']} scored pixels ({scene.num_frames} frames of "
          f"{scene.width}x{scene.height}, DINOv2 patch {patch} px)")
    print(f"{'method':<15} {'hidden acc':>10} {'class IoU':>10} {'acc':>8}")
    for name in ("propagated", "nearest_known"):
        s = result[name]
        print(f"{name:<15} {100 * s['hidden_acc']:>10.1f} {100 * s['class_iou']:>10.1f} "
              f"{100 * s['acc']:>8.1f}")
    print("seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in result["seconds"].items()))


if __name__ == "__main__":
    app.run(main)
