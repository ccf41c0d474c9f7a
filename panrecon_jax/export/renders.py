"""Render a trained field to PNGs at test poses and along a smooth novel-view path.

A render function has the signature `render_fn(K [3, 3], c2w [4, 4], height, width) -> dict`
with 'rgb' float [H, W, 3] in [0, 1], 'depth' float [H, W] metres (z-depth, 0 = none),
'semantic' int [H, W], 'instance' int [H, W]; poses are OpenCV camera-to-world.

Files per view in the renders folder (docs/workdir.md):
  <view>_rgb.png, <view>_depth.png, <view>_semantic.png, <view>_instance.png,
  <view>_panoptic.png               uint8 RGB, colour-mapped for looking at (palettes.py);
  <view>_semantic_id.png, <view>_instance_id.png, <view>_panoptic_id.png
                                     uint16 raw ids for tools (panoptic = semantic*1000+instance);
  <view>_depth_mm.png                uint16 depth in millimetres (0 = none or beyond 65.535 m).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import palettes
from panrecon_jax.streaming import threaded_map
from panrecon_jax.workdir import write_png

RENDER_THREADS = 2  # views rendered at once (write_renders; docs/stages.md, "Threads")

RenderFn = Callable[[np.ndarray, np.ndarray, int, int], Mapping[str, np.ndarray]]
UINT16_MAX = np.iinfo(np.uint16).max


def check_poses(c2w: np.ndarray, *, what: str = "c2w") -> np.ndarray:
    """float64 [N, 4, 4] copy of finite rigid camera-to-world poses, else a ValueError."""
    c2w = np.asarray(c2w, np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(c2w) == 0:
        raise ValueError(f"{what}: expected [N, 4, 4] poses with N >= 1, got {c2w.shape}")
    if not np.isfinite(c2w).all():
        raise ValueError(f"{what}: poses {np.flatnonzero(~np.isfinite(c2w).all((1, 2)))} "
                         "are not finite")
    if not np.allclose(c2w[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{what}: the last row of every pose must be [0, 0, 0, 1]")
    return c2w


def smooth_path(c2w: np.ndarray, n_views: int) -> np.ndarray:
    """float64 [n_views, 4, 4] rigid poses on a C2 path through the key poses c2w [N, 4, 4].

    Key k sits at path time k; the path samples times linspace(0, N - 1, n_views), so with
    (n_views - 1) a multiple of (N - 1) every key pose is on the path. Positions follow a
    natural cubic spline, rotations a rotation spline (continuous angular rate).
    """
    c2w = check_poses(c2w, what="smooth_path key poses")
    if n_views < 1:
        raise ValueError(f"smooth_path: n_views must be >= 1, got {n_views}")
    n = len(c2w)
    out = np.tile(np.eye(4), (n_views, 1, 1))
    if n == 1:
        rot = Rotation.from_matrix(c2w[:, :3, :3])
        out[:, :3, :3] = rot.as_matrix()[0]
        out[:, :3, 3] = c2w[0, :3, 3]
        return out
    key_times = np.arange(n, dtype=np.float64)
    times = np.linspace(0.0, n - 1.0, n_views)
    positions = CubicSpline(key_times, c2w[:, :3, 3], bc_type="natural")(times)
    rotations = RotationSpline(key_times, Rotation.from_matrix(c2w[:, :3, :3]))(times)
    out[:, :3, :3] = rotations.as_matrix()
    out[:, :3, 3] = positions
    return out


def scaled_camera(K: np.ndarray, height: int, width: int,
                  scale: float) -> tuple[np.ndarray, int, int]:
    """(K' [3, 3], height', width') for an image resized by `scale` (pixel-centre convention)."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be [3, 3], got {K.shape}")
    if not scale > 0:
        raise ValueError(f"render scale must be > 0, got {scale}")
    h, w = max(1, int(round(height * scale))), max(1, int(round(width * scale)))
    sx, sy = w / width, h / height
    out = K.copy()
    out[0, 0], out[0, 1], out[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return out, h, w


def _check_render(view: str, out: Mapping[str, np.ndarray], height: int, width: int):
    missing = [k for k in ("rgb", "depth", "semantic", "instance") if k not in out]
    if missing:
        raise ValueError(f"render of view {view!r}: render_fn output lacks {missing}")
    arrays = {k: np.asarray(out[k]) for k in ("rgb", "depth", "semantic", "instance")}
    expected = {"rgb": (height, width, 3), "depth": (height, width),
                "semantic": (height, width), "instance": (height, width)}
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise ValueError(f"render of view {view!r}: {key} must be {shape}, got "
                             f"{arrays[key].shape}")
    for key in ("semantic", "instance"):
        if not np.issubdtype(arrays[key].dtype, np.integer):
            raise ValueError(f"render of view {view!r}: {key} must be integer ids, got "
                             f"{arrays[key].dtype}")
    return arrays


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """uint16 [H, W] millimetres from depth [H, W] metres; none, invalid or too far -> 0."""
    depth = np.asarray(depth, np.float64)
    mm = np.round(np.where(np.isfinite(depth), depth, 0.0) * 1000.0)
    return np.where((mm > 0) & (mm <= UINT16_MAX), mm, 0).astype(np.uint16)


def write_view(folder: str | os.PathLike, view: str, images: Mapping[str, np.ndarray],
               classes: ClassRegistry, *,
               depth_range: tuple[float, float] | None = None) -> dict[str, Path]:
    """Write one rendered view's PNGs (module docstring); return {kind: path}.

    images: 'rgb' float [H, W, 3] in [0, 1] (or uint8), 'depth' [H, W] m, 'semantic' and
    'instance' int [H, W]; depth_range: (near, far) m of the depth colour map.
    """
    folder = Path(folder)
    height, width = np.asarray(images["depth"]).shape[:2] if "depth" in images else (0, 0)
    arrays = _check_render(view, images, height, width)
    semantic, instance = palettes.check_labels(arrays["semantic"], arrays["instance"], classes,
                                               what=f"render of view {view!r}")
    panoptic = palettes.panoptic_ids(semantic, instance)
    if panoptic.max(initial=0) > UINT16_MAX:
        raise ValueError(f"render of view {view!r}: panoptic ids up to {panoptic.max()} do not "
                         "fit a uint16 PNG (more than 65 classes)")
    rgb = arrays["rgb"]
    if rgb.dtype != np.uint8:
        rgb = np.round(np.clip(np.nan_to_num(rgb.astype(np.float64)), 0.0, 1.0) * 255)
    images_out = {
        "rgb": rgb.astype(np.uint8),
        "depth": palettes.depth_colors(arrays["depth"], depth_range=depth_range),
        "semantic": palettes.semantic_colors(semantic, classes),
        "instance": palettes.instance_colors(instance),
        "panoptic": palettes.panoptic_colors(semantic, instance, classes),
        "semantic_id": semantic.astype(np.uint16),
        "instance_id": instance.astype(np.uint16),
        "panoptic_id": panoptic.astype(np.uint16),
        "depth_mm": depth_to_mm(arrays["depth"]),
    }
    paths = {}
    for kind, image in images_out.items():
        paths[kind] = folder / f"{view}_{kind}.png"
        write_png(paths[kind], image)
    return paths


def write_renders(folder: str | os.PathLike, render_fn: RenderFn, K: np.ndarray,
                  c2w: np.ndarray, height: int, width: int, classes: ClassRegistry, *,
                  names: Sequence[str] | None = None,
                  depth_range: tuple[float, float] | None = None) -> dict[str, dict[str, Path]]:
    """Render every pose and write its PNGs; return {view name: {kind: path}}.

    K: float [3, 3] shared or [N, 3, 3] per view; c2w: float [N, 4, 4] OpenCV camera-to-world;
    names: N view names (default view_000, ...); depth_range: (near, far) m for every view's
    depth colour map (default per view, see palettes.depth_colors).
    """
    c2w = check_poses(c2w)
    K = np.asarray(K, np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (len(c2w), 3, 3))
    if K.shape != (len(c2w), 3, 3):
        raise ValueError(f"K must be [3, 3] or [{len(c2w)}, 3, 3], got {K.shape}")
    names = [f"view_{i:03d}" for i in range(len(c2w))] if names is None else list(names)
    if len(names) != len(c2w) or len(set(names)) != len(names):
        raise ValueError(f"names: need {len(c2w)} distinct view names, got {len(names)}")
    out = {}
    # two views in flight: one view's NumPy (mesh raster, labels) runs beside the other's XLA
    rendered = threaded_map(lambda i: render_fn(K[i], c2w[i], int(height), int(width)),
                            len(c2w), workers=RENDER_THREADS)
    with contextlib.closing(rendered):  # an error here cancels the renders not yet started
        for name, images in zip(names, rendered):
            images = _check_render(name, images, int(height), int(width))
            out[name] = write_view(folder, name, images, classes, depth_range=depth_range)
    return out


def write_path_renders(folder: str | os.PathLike, render_fn: RenderFn, K: np.ndarray,
                       key_c2w: np.ndarray, n_views: int, height: int, width: int,
                       classes: ClassRegistry, *, prefix: str = "path",
                       depth_range: tuple[float, float] | None = None
                       ) -> dict[str, dict[str, Path]]:
    """Render n_views poses of smooth_path(key_c2w) as <prefix>_000 ...; K: float [3, 3]."""
    poses = smooth_path(key_c2w, n_views)
    names = [f"{prefix}_{i:03d}" for i in range(n_views)]
    return write_renders(folder, render_fn, K, poses, height, width, classes, names=names,
                         depth_range=depth_range)
