"""The synthetic street (KITTI-360-like): ~100 m drive, road/sidewalk/building/vegetation stuff.

Run:  python experiments/reconstruct.py --config configs/synthetic_street.py
      (add --config.data.synthetic.street_depth=lidar for sparse LiDAR-like depth)
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402

from panrecon_jax.data.synthetic_street import STREET_CLASSES  # noqa: E402 (with the generator)


def get_config():
    c = base.get_config()
    c.name = "synthetic_street"
    c.data.source = "synthetic_street"
    c.data.classes = STREET_CLASSES
    c.data.synthetic.num_frames = 100
    c.data.synthetic.fov_deg = 80.0
    c.field.sampling.band_m = 0.3
    c.field.sdf_tau_m = 0.5
    c.association.visibility_tol_m = 0.3
    c.field.max_instances = 96  # the street has ~50 instances (+ slot 0)
    return c
