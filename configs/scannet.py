"""ScanNet V2 after SensReader export: `python experiments/reconstruct.py --config configs/scannet.py:scene0087_02 --config.data.path=/data/scannet/scans`.

The scene folder holds color/, depth/, pose/, intrinsic/ (and optionally label-filt/,
instance-filt/ with scannetv2-labels.combined.tsv for evaluation).
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402

SCANNET_CLASSES = base.ROOM_CLASSES[:3] + (
    "chair|chair|thing", "table|table. desk|thing", "sofa|sofa. couch|thing",
    "cabinet|cabinet|thing", "bed|bed|thing", "bookshelf|bookshelf|thing",
    "door|door|thing", "window|window|thing", "picture|picture|thing",
    "counter|counter|thing", "refrigerator|refrigerator|thing", "toilet|toilet|thing",
    "sink|sink|thing", "bathtub|bathtub|thing",
)


def get_config(scene: str = "scene0087_02"):
    c = base.get_config()
    c.name = f"scannet_{scene}"
    c.data.source = "scannet"
    c.data.scene = scene
    c.data.path = "data/scannet/scans"
    c.data.frame_stride = 10
    c.data.depth_max = 6.0
    c.data.classes = SCANNET_CLASSES
    return c
