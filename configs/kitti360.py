"""KITTI-360: `python experiments/reconstruct.py --config configs/kitti360.py --config.data.path=/data/KITTI-360`.

Depth comes from the Velodyne scans projected into the rectified camera (sparse).
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402
import synthetic_street  # noqa: E402


def get_config(sequence: str = "2013_05_28_drive_0000_sync"):
    c = base.get_config()
    c.name = f"kitti360_{sequence}"
    c.data.source = "kitti360"
    c.data.scene = sequence
    c.data.path = "data/KITTI-360"
    c.data.max_frames = 200
    c.data.depth_max = 80.0
    c.data.classes = synthetic_street.STREET_CLASSES
    synthetic_street.outdoor(c)
    return c
