"""One entry point from a config to a Scene: `load_scene(config)` dispatches on data.source."""

from __future__ import annotations

from pathlib import Path

import ml_collections
import numpy as np

from panrecon_jax.data import readers
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene

SOURCES = ("synthetic_room", "synthetic_street", "scannet", "kitti360", "sevenscenes", "replica",
           "replica_nice", "tum", "nerfstudio")


def load_scene(config: ml_collections.ConfigDict) -> Scene:
    """The Scene described by config.data (source, path, scene, stride, limits, classes)."""
    d = config.data
    source = d.source
    if source not in SOURCES:
        raise ValueError(f"config.data.source={source!r} is not one of {list(SOURCES)}")
    intrinsics = tuple(d.intrinsics)
    if source.startswith("synthetic_"):
        if intrinsics:
            raise ValueError(f"config.data.intrinsics={intrinsics} applies to real data; "
                             f"synthetic scenes take their K from data.synthetic.fov_deg")
        from panrecon_jax.data.synthetic import make_synthetic_scene

        return make_synthetic_scene(config)
    if not d.path:
        raise ValueError(f"config.data.path is empty: set it to the {source} dataset folder")
    classes = ClassRegistry.from_specs(d.classes)
    common = dict(classes=classes, frame_stride=int(d.frame_stride),
                  max_frames=int(d.max_frames), depth_max=float(d.depth_max))
    path = Path(d.path)
    folder = path / d.scene if d.scene else path
    if source == "scannet":
        from panrecon_jax.data.scannet import load_scannet

        scene = load_scannet(path, d.scene, depth_scale=float(d.depth_scale), **common)
        return _with_intrinsics(scene, intrinsics)
    if source == "kitti360":
        if intrinsics:
            raise ValueError("config.data.intrinsics is not supported for kitti360: the LiDAR "
                             "is projected with calibration/perspective.txt, edit that instead")
        from panrecon_jax.data.kitti360 import load_kitti360

        return load_kitti360(path, d.scene, first_frame=int(d.first_frame), **common)
    common["intrinsics"] = intrinsics
    if source == "sevenscenes":
        from panrecon_jax.data.sevenscenes import load_sevenscenes

        return load_sevenscenes(folder, depth_scale=float(d.depth_scale), **common)
    if source == "tum":
        from panrecon_jax.data.tum import load_tum

        return load_tum(folder, depth_scale=float(d.depth_scale),
                        max_time_diff_s=float(d.max_time_diff_s), **common)
    if source == "nerfstudio":
        from panrecon_jax.data.nerfstudio import load_nerfstudio

        return load_nerfstudio(folder, **common)
    if source == "replica_nice":
        from panrecon_jax.data.replica import load_replica_nice

        return load_replica_nice(folder, **common)
    from panrecon_jax.data.replica import load_replica

    return load_replica(path, d.scene, label_names=tuple(d.label_names),
                        raw_labels=bool(d.raw_labels), depth_scale=float(d.depth_scale), **common)


def _with_intrinsics(scene: Scene, intrinsics: tuple) -> Scene:
    """`scene` with every frame's K replaced by config.data.intrinsics (when given)."""
    if intrinsics:
        K = readers.intrinsics_matrix(intrinsics, what="config.data.intrinsics")
        scene.K = np.broadcast_to(K, scene.K.shape).copy()
    return scene
