"""nerfstudio data folder with depth: `python experiments/reconstruct.py --config configs/nerfstudio.py:/data/my_scan`.

The folder holds transforms.json (per-frame file_path, depth_file_path, transform_matrix) and
its images, e.g. what `ns-process-data record3d|polycam` writes (panrecon_jax/data/nerfstudio.py).
No labels exist for this data: give masks with the precomputed backend
(experiments/import_masks.py converts common tools' outputs).
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402


def get_config(path: str = "data/nerfstudio/scan"):
    c = base.get_config()
    c.name = "nerfstudio_" + pathlib.Path(path).name
    c.data.source = "nerfstudio"
    c.data.path = path
    c.data.depth_max = 6.0  # phone LiDAR / ToF depth beyond ~6 m is unreliable
    c.data.test_every = 5
    c.perception.masks.backend = "precomputed"
    c.perception.features.backend = "none"
    return c
