"""The default scene: the built-in synthetic room with ground truth, `realistic` perception.

Run:  python experiments/reconstruct.py --config configs/synthetic_room.py
Gives a panoptic mesh, renders and eval/metrics.json under runs/synthetic_room/.
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402


def get_config():
    c = base.get_config()
    c.name = "synthetic_room"
    c.data.source = "synthetic_room"
    return c
