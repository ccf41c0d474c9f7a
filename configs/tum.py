"""TUM RGB-D sequence as published: `python experiments/reconstruct.py --config configs/tum.py:/data/tum/rgbd_dataset_freiburg1_desk`.

The folder holds rgb.txt, depth.txt, groundtruth.txt and rgb/, depth/ (panrecon_jax/data/tum.py).
Intrinsics come from the folder name (freiburg1/2/3); override with
--config.data.intrinsics="(fx, fy, cx, cy)". No labels exist for this data: give masks with
the precomputed backend (experiments/import_masks.py converts common tools' outputs).
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402


def get_config(path: str = "data/tum/rgbd_dataset_freiburg1_desk"):
    c = base.get_config()
    c.name = "tum_" + pathlib.Path(path).name
    c.data.source = "tum"
    c.data.path = path
    c.data.depth_scale = 5000.0  # TUM depth PNGs: 5000 units per metre
    c.data.depth_max = 6.0  # Kinect depth beyond ~6 m is too noisy to fuse
    c.data.max_time_diff_s = 0.02  # TUM's associate.py default
    c.data.test_every = 5
    c.perception.masks.backend = "precomputed"
    c.perception.features.backend = "none"
    return c
