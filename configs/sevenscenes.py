"""7-Scenes / 3DMatch layout; defaults to the real redkitchen-50 frames in ../shared/data.

Run:  python experiments/reconstruct.py --config configs/sevenscenes.py --config.pipeline.stop_after=stage1
No labels exist for this data: use it for geometry and speed (stage 1).
A 3DMatch / 7-Scenes scene folder of seq-XX/ sub-folders loads all its sequences (frames named
seq-XX_frame-XXXXXX); a single seq-XX/ folder finds camera-intrinsics.txt one level up.
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402


def get_config(path: str = "../shared/data/redkitchen-50"):
    c = base.get_config()
    c.name = "sevenscenes_" + pathlib.Path(path).name
    c.data.source = "sevenscenes"
    c.data.path = path
    c.data.test_every = 5
    c.data.depth_max = 6.0
    # real Kinect depth, 40 training frames of 640x480: 600 steps give a held-out median depth
    # error of 2.4 cm (350: 3.1 cm; experiments/heldout_depth.py)
    c.train.stage1_steps = 600
    c.perception.masks.backend = "precomputed"
    c.perception.features.backend = "none"
    return c
