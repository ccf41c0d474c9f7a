"""KITTI-360: a 200-frame segment of one sequence, sparse Velodyne depth, the street's settings.

Run:  python experiments/reconstruct.py --config configs/kitti360.py --config.data.path=/data/KITTI-360
      python experiments/reconstruct.py --config configs/kitti360.py:2013_05_28_drive_0000_sync,3000 \
          --config.data.path=/data/KITTI-360      # the 200 frames from frame 0000003000 on
The config argument is '<sequence>' or '<sequence>,<first frame number>'; it names the run
(runs/kitti360_<sequence>_<first>), so segments of one sequence get their own workdirs.
Depth comes from the Velodyne scans projected into the rectified camera (sparse).
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402
import synthetic_street  # noqa: E402

SEGMENT_FRAMES = 200


def get_config(segment: str = "2013_05_28_drive_0000_sync"):
    sequence, _, first = segment.partition(",")
    try:
        first_frame = int(first or 0)
    except ValueError:
        raise ValueError(f"configs/kitti360.py:{segment}: expected '<sequence>' or "
                         f"'<sequence>,<first frame number>'") from None
    c = base.get_config()
    c.name = f"kitti360_{sequence}_{first_frame:010d}"
    c.data.source = "kitti360"
    c.data.scene = sequence
    c.data.path = "data/KITTI-360"
    c.data.first_frame = first_frame
    c.data.max_frames = SEGMENT_FRAMES
    c.data.depth_max = 80.0
    c.data.classes = synthetic_street.STREET_CLASSES
    synthetic_street.outdoor(c)
    c.field.max_instances = 96  # as the street: a 200-frame segment holds tens of cars, poles
    c.train.stage1_steps = 500  # as the street (configs/synthetic_street.py)
    return c
