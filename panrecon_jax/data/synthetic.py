"""Procedural scenes with ground truth: the entry point every user runs first (docs/data_flow.md).

`make_synthetic_scene(config)` reads config.data.source ("synthetic_room" |
"synthetic_street"), config.data.synthetic.* and config.seed, and returns a `Scene` with
rgb, z-depth, OpenCV c2w poses, K, GT semantic / instance maps (uint16, instance ids global
and stable across frames, stuff = 0) and the labelled GT mesh (world metres, vertex
attributes 'semantic' and 'instance'). Deterministic from the seed. With the default
`data.synthetic.sensor = "realistic"`, rgb / depth / c2w carry simulated sensor error and
the exact depth and poses are in `gt_depth` / `gt_c2w` (evaluation only).
"""

from __future__ import annotations

import cv2
import numpy as np

from panrecon_jax.data.classes import instance_palette
from panrecon_jax.data.scene import Scene
from panrecon_jax.data.sensor import apply_sensor, sensor_mode
from panrecon_jax.data.synthetic_room import ROOM_CLASSES, make_room
from panrecon_jax.data.synthetic_street import STREET_CLASSES, make_street

SOURCES = ("synthetic_room", "synthetic_street")

__all__ = ["ROOM_CLASSES", "SOURCES", "STREET_CLASSES", "make_room", "make_street",
           "make_synthetic_scene", "preview"]


def make_synthetic_scene(config) -> Scene:
    """The synthetic Scene named by config.data.source, from config.seed, as its sensor sees it.

    config.data.synthetic.sensor = "realistic" gives depth noise and holes, RGB noise,
    exposure and blur, and drifted poses (data/sensor.py), with the exact depth and poses
    in gt_depth / gt_c2w for evaluation only; "clean" gives the exact rendering.
    """
    source = str(config.data.source)
    cfg, seed = config.data.synthetic, int(config.seed)
    sensor_mode(cfg)  # a bad mode fails before the (slow) rendering
    if source == "synthetic_room":
        scene, lidar = make_room(cfg, seed=seed), False
    elif source == "synthetic_street":
        scene, lidar = make_street(cfg, seed=seed), str(cfg.street_depth) == "lidar"
    else:
        raise ValueError(f"data.source={source!r} is not a synthetic scene; expected one of "
                         f"{SOURCES}")
    return apply_sensor(scene, cfg, seed=seed, lidar=lidar)


def _depth_colors(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """uint8 [H, W, 3] turbo colours of depth (square-root scale), no depth = black."""
    x = np.sqrt(np.clip(depth / max(max_depth, 1e-6), 0.0, 1.0))
    rgb = cv2.applyColorMap(np.round(x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where(depth[..., None] > 0, rgb, 0).astype(np.uint8)


def preview(scene: Scene, frames: int = 4) -> np.ndarray:
    """uint8 [rows * H, 4 * W, 3]: rgb | depth | semantic | instance for `frames` spread frames."""
    idx = np.unique(np.linspace(0, scene.num_frames - 1, max(1, frames)).round().astype(int))
    depth = np.stack([np.asarray(scene.depth[int(i)]) for i in idx])
    max_depth = float(np.percentile(depth[depth > 0], 99)) if (depth > 0).any() else 1.0
    class_colors = scene.classes.colors() if scene.classes is not None else None
    rows = []
    for k, i in enumerate(idx):
        cols = [np.asarray(scene.rgb[int(i)]), _depth_colors(depth[k], max_depth)]
        if scene.has_labels:
            sem = np.asarray(scene.semantic[int(i)])
            inst = np.asarray(scene.instance[int(i)])
            cols.append(class_colors[np.minimum(sem, len(class_colors) - 1)]
                        if class_colors is not None else instance_palette(int(sem.max()) + 1)[sem])
            cols.append(instance_palette(int(inst.max()) + 1)[inst])
        rows.append(np.concatenate(cols, axis=1))
    return np.concatenate(rows, axis=0)
