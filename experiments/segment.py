"""Run the configured 2D perception (masks + features) over a scene into <workdir>/perception/.

  python experiments/segment.py --config configs/synthetic_room.py --workdir /tmp/seg
  python experiments/segment.py --config configs/sevenscenes.py \
      --config.perception.masks.backend=onnx --config.perception.onnx.groundingdino=gd.onnx ...

Writes per-frame uint16 semantic/instance PNGs, a JSON of instances, overlays/, the PCA
features (features.npy, pca.npz) and done.json. Re-running continues a killed run.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/synthetic_room.py", "Experiment config file (configs/*.py[:arg]).",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "", "Run folder (default runs/<config name>).")


def main(argv):
    del argv
    from panrecon_jax.config import workdir_of
    from panrecon_jax.data.load import load_scene
    from panrecon_jax.perception.stage import run_perception

    config = _CONFIG.value
    if _WORKDIR.value:
        config.workdir = _WORKDIR.value
    scene = load_scene(config)
    done = run_perception(scene, config, workdir_of(config))
    print(f"perception: {len(done['frames'])} frames -> {workdir_of(config) / 'perception'}"
          + (f", features {done['feature_shape']} (PCA keeps "
             f"{100 * done['pca_explained']:.1f}% of the variance)" if done["feature_shape"]
             else ""))


if __name__ == "__main__":
    app.run(main)
