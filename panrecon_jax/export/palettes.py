"""Colours for labels and depth, one place, so meshes, renders and figures look the same.

Conventions (docs/conventions.md): semantic id 0 = void (black), 1..C = registry classes in
order; instance id 0 = none (black), global ids 1..N; stuff classes carry no instance.

Panoptic colouring: a stuff pixel (or a thing pixel without an instance) gets its class
colour; a thing instance gets its distinct instance colour tinted towards its class colour,
`(1 - PANOPTIC_TINT) * instance + PANOPTIC_TINT * class`, so neighbouring instances stay
apart while the class still reads at a glance; void is black.
"""

from __future__ import annotations

import cv2
import numpy as np

from panrecon_jax.data.classes import ClassRegistry, instance_palette

PANOPTIC_TINT = 0.35  # share of the class colour in a thing instance's colour (ours)
PANOPTIC_DIVISOR = 1000  # panoptic = semantic * 1000 + instance (docs/conventions.md)


def check_labels(semantic: np.ndarray, instance: np.ndarray, classes: ClassRegistry,
                 *, what: str = "labels") -> tuple[np.ndarray, np.ndarray]:
    """Validate id arrays of one shape; return int64 copies with stuff and void instances set to 0.

    semantic, instance: integer [...] ids. Stuff has no instances (docs/conventions.md), so an id
    on a stuff or void element is dropped rather than written into the panoptic id.
    """
    semantic = np.asarray(semantic)
    instance = np.asarray(instance)
    for name, arr in (("semantic", semantic), ("instance", instance)):
        if not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool):
            raise ValueError(f"{what}: {name} ids must be integers, got dtype {arr.dtype}")
    if semantic.shape != instance.shape:
        raise ValueError(f"{what}: semantic shape {semantic.shape} != instance shape "
                         f"{instance.shape}")
    semantic = semantic.astype(np.int64)
    instance = instance.astype(np.int64)
    if semantic.size:
        if semantic.min() < 0 or semantic.max() > classes.num_classes:
            raise ValueError(f"{what}: semantic ids must be in 0..{classes.num_classes} "
                             f"(0 = void), got {semantic.min()}..{semantic.max()}")
        if instance.min() < 0 or instance.max() >= PANOPTIC_DIVISOR:
            raise ValueError(f"{what}: instance ids must be in 0..{PANOPTIC_DIVISOR - 1} for "
                             f"panoptic = semantic * {PANOPTIC_DIVISOR} + instance, got "
                             f"{instance.min()}..{instance.max()}")
    instance = np.where(classes.thing_mask()[semantic], instance, 0)
    return semantic, instance


def panoptic_ids(semantic: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """int64 [...]: semantic * 1000 + instance, for ids already passed through check_labels."""
    return np.asarray(semantic, np.int64) * PANOPTIC_DIVISOR + np.asarray(instance, np.int64)


def semantic_colors(semantic: np.ndarray, classes: ClassRegistry) -> np.ndarray:
    """uint8 [..., 3]: the registry colour of each semantic id (void = black)."""
    semantic = np.asarray(semantic)
    if semantic.size and (semantic.min() < 0 or semantic.max() > classes.num_classes):
        raise ValueError(f"semantic ids must be in 0..{classes.num_classes}, got "
                         f"{semantic.min()}..{semantic.max()}")
    return classes.colors()[semantic.astype(np.int64)]


def instance_colors(instance: np.ndarray) -> np.ndarray:
    """uint8 [..., 3]: a distinct colour per instance id, stable across calls (0 = black)."""
    instance = np.asarray(instance).astype(np.int64)
    if instance.size and instance.min() < 0:
        raise ValueError(f"instance ids must be >= 0, got {instance.min()}")
    n = int(instance.max()) + 1 if instance.size else 1
    return instance_palette(max(n, 2))[instance]


def panoptic_colors(semantic: np.ndarray, instance: np.ndarray,
                    classes: ClassRegistry) -> np.ndarray:
    """uint8 [..., 3]: stuff in class colour, thing instances in tinted instance colour."""
    semantic, instance = check_labels(semantic, instance, classes)
    cls = semantic_colors(semantic, classes).astype(np.float64)
    ins = instance_colors(instance).astype(np.float64)
    tinted = (1.0 - PANOPTIC_TINT) * ins + PANOPTIC_TINT * cls
    out = np.where((instance > 0)[..., None], tinted, cls)
    return np.round(out).astype(np.uint8)


def depth_colors(depth: np.ndarray, *, depth_range: tuple[float, float] | None = None,
                 colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """uint8 [H, W, 3] RGB colour map of depth [H, W] metres; invalid (<= 0, non-finite) = black.

    depth_range: (near, far) metres mapped to the ends of the colour map; default the 1st and
    99th percentiles of the valid depth of this image.
    """
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if depth_range is None:
        if valid.any():
            near, far = np.percentile(depth[valid], [1.0, 99.0])
        else:
            near, far = 0.0, 1.0
    else:
        near, far = (float(v) for v in depth_range)
    if not far > near:
        far = near + 1e-6
    t = np.clip((np.where(valid, depth, near) - near) / (far - near), 0.0, 1.0)
    grey = np.round(t * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(grey, colormap), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb
