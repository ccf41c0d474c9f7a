"""One entry point from a config to a Scene: `load_scene(config)` dispatches on data.source."""

from __future__ import annotations

from pathlib import Path

import ml_collections

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene

SOURCES = ("synthetic_room", "synthetic_street", "scannet", "kitti360", "sevenscenes", "replica")


def load_scene(config: ml_collections.ConfigDict) -> Scene:
    """The Scene described by config.data (source, path, scene, stride, limits, classes)."""
    d = config.data
    source = d.source
    if source not in SOURCES:
        raise ValueError(f"config.data.source={source!r} is not one of {list(SOURCES)}")
    if source.startswith("synthetic_"):
        from panrecon_jax.data.synthetic import make_synthetic_scene

        return make_synthetic_scene(config)
    if not d.path:
        raise ValueError(f"config.data.path is empty: set it to the {source} dataset folder")
    classes = ClassRegistry.from_specs(d.classes)
    common = dict(classes=classes, frame_stride=int(d.frame_stride),
                  max_frames=int(d.max_frames), depth_max=float(d.depth_max))
    path = Path(d.path)
    if source == "scannet":
        from panrecon_jax.data.scannet import load_scannet

        return load_scannet(path, d.scene, depth_scale=float(d.depth_scale), **common)
    if source == "kitti360":
        from panrecon_jax.data.kitti360 import load_kitti360

        return load_kitti360(path, d.scene, **common)
    if source == "sevenscenes":
        from panrecon_jax.data.sevenscenes import load_sevenscenes

        folder = path / d.scene if d.scene else path
        return load_sevenscenes(folder, depth_scale=float(d.depth_scale), **common)
    from panrecon_jax.data.replica import load_replica

    return load_replica(path, d.scene, label_names=tuple(d.label_names),
                        raw_labels=bool(d.raw_labels), depth_scale=float(d.depth_scale), **common)
