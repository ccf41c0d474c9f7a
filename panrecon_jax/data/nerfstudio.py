"""nerfstudio `transforms.json` with depth (Record3D, Polycam, Stray Scanner after ns-process-data).

Folder layout:
  transforms.json    {"fl_x", "fl_y", "cx", "cy", "w", "h"  (global, or per frame),
                      "depth_unit_scale_factor": metres per raw depth unit (default 1e-3;
                       nerfstudio's dataparser option of that name, read here from the file),
                      "frames": [{"file_path": "images/frame_00001.png",
                                  "depth_file_path": "depth/frame_00001.png",
                                  "transform_matrix": 4x4 camera-to-world}, ...]}
  the image and depth files, paths relative to the folder; depth is an integer PNG or a
  float .npy, raw units times depth_unit_scale_factor = metres, 0 = none
`transform_matrix` uses OpenGL camera axes (x right, y up, z backward); we flip the camera's
y and z axes to get OpenCV axes. The Scene is at the depth resolution: colour is resized
to it and K (given for the w x h colour images) scaled. nerfstudio (like COLMAP) puts pixel
centres at +0.5 (the corner convention), ours at integers (docs/conventions.md), so cx and cy
are shifted by -0.5 on load. Frames are sorted by file_path (as
nerfstudio does) and named by the colour file's stem.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from panrecon_jax.data import readers
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames, Scene
from panrecon_jax.workdir import read_json

DEPTH_UNIT_SCALE = 1e-3  # nerfstudio's default depth_unit_scale_factor (millimetre PNGs)
PIXEL_CENTRE_OFFSET = 0.5  # nerfstudio's pixel centres sit at (i + 0.5, j + 0.5)
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # right-multiplied: flips camera y and z
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


@dataclasses.dataclass(frozen=True)
class NpyDepthReader:
    """float32 [H, W] metres from a float .npy depth map of `unit` metres per raw unit."""

    unit: float
    depth_max: float = 0.0  # metres; beyond -> 0 (0 = keep all)

    def __call__(self, path: Path) -> np.ndarray:
        try:
            raw = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: not a NumPy depth array ({e})") from None
        if raw.ndim == 3 and raw.shape[-1] == 1:
            raw = raw[..., 0]
        if raw.ndim != 2 or raw.dtype.kind not in "fiu":
            raise ValueError(f"{path}: depth must be a numeric [H, W] array, got {raw.dtype} "
                             f"{raw.shape}")
        return readers.clear_invalid_depth(raw.astype(np.float32) * np.float32(self.unit),
                                           self.depth_max)


def _frame_intrinsics(meta: dict, frame: dict, path: Path, k: int) -> tuple[np.ndarray, tuple]:
    """(K [3, 3] of the colour image, (h, w) or None) from the frame's keys over the global ones."""
    values = {key: frame.get(key, meta.get(key)) for key in (*_INTRINSIC_KEYS, "w", "h")}
    missing = [key for key in _INTRINSIC_KEYS if values[key] is None]
    if missing:
        raise ValueError(f"{path}: frame {k} ({frame.get('file_path')}) has no {missing}, "
                         f"neither per frame nor global")
    K = readers.intrinsics_matrix([values[key] for key in _INTRINSIC_KEYS],
                                  what=f"{path} frame {k}")
    K[:2, 2] -= PIXEL_CENTRE_OFFSET  # corner convention -> integer pixel centres
    hw = (int(values["h"]), int(values["w"])) if values["w"] and values["h"] else None
    return K, hw


def _pose(frame: dict, path: Path, k: int) -> np.ndarray:
    """OpenCV camera-to-world [4, 4] from a frame's OpenGL transform_matrix (4x4 or 3x4)."""
    try:
        m = np.asarray(frame["transform_matrix"], np.float64)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: frame {k} needs a numeric 'transform_matrix' (4x4)") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise ValueError(f"{path}: frame {k} transform_matrix must be 4x4, got {m.shape}")
    return m @ OPENGL_TO_OPENCV


def load_nerfstudio(folder: str | Path, *, classes: ClassRegistry | None = None,
                    frame_stride: int = 1, max_frames: int = 0, depth_max: float = 0.0,
                    intrinsics: Sequence[float] = ()) -> Scene:
    """A nerfstudio data folder (transforms.json with depth) as a lazy Scene.

    `intrinsics` = (fx, fy, cx, cy) at the depth resolution replaces the file's.
    """
    folder = Path(folder)
    path = folder / "transforms.json" if folder.is_dir() else folder
    if not path.is_file():
        raise FileNotFoundError(f"{path}: nerfstudio transforms.json not found")
    folder = path.parent
    meta = read_json(path)
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise ValueError(f'{path}: expected {{"frames": [{{"file_path", "depth_file_path", '
                         f'"transform_matrix"}}, ...]}} with at least one frame')
    for k, f in enumerate(frames):
        lacking = [key for key in ("file_path", "depth_file_path") if not isinstance(f, dict)
                   or key not in f]
        if lacking:
            raise ValueError(f"{path}: frame {k} lacks {lacking} (this loader needs depth: "
                             f"ns-process-data of Record3D / Polycam / Stray Scanner writes it)")
    distortion = {key: meta[key] for key in _DISTORTION_KEYS if meta.get(key)}
    if distortion:
        warnings.warn(f"{path}: distortion {distortion} is ignored; images are used as they "
                      f"are (undistort them first if it matters)", stacklevel=2)
    unit = float(meta.get("depth_unit_scale_factor", DEPTH_UNIT_SCALE))
    if not np.isfinite(unit) or unit <= 0:
        raise ValueError(f"{path}: depth_unit_scale_factor must be > 0 (metres per raw unit), "
                         f"got {unit}")
    order = sorted(range(len(frames)), key=lambda k: str(frames[k]["file_path"]))
    order = [order[i] for i in readers.frame_indices(len(order), stride=frame_stride,
                                                     max_frames=max_frames)]
    rgb_paths = [folder / frames[k]["file_path"] for k in order]
    depth_paths = [folder / frames[k]["depth_file_path"] for k in order]
    readers.require_files(rgb_paths + depth_paths, path, "listed files")
    c2w = np.stack([_pose(frames[k], path, k) for k in order])
    npy = depth_paths[0].suffix.lower() == ".npy"
    reader = (NpyDepthReader(unit, depth_max) if npy
              else readers.DepthPNGReader(1.0 / unit, depth_max))
    depth_hw = tuple(reader(depth_paths[0]).shape) if npy else readers.image_hw(depth_paths[0])
    if len(intrinsics):
        K = readers.intrinsics_matrix(intrinsics, what="config.data.intrinsics")
    else:
        color_hw = None
        Ks = []
        for k, p in zip(order, rgb_paths):
            K_color, hw = _frame_intrinsics(meta, frames[k], path, k)
            if hw is None:
                color_hw = color_hw or readers.image_hw(p)
                hw = color_hw
            Ks.append(readers.scale_intrinsics(K_color, hw, depth_hw))
        K = np.stack(Ks)
    rgb = LazyFrames(rgb_paths, readers.ColorReader(*depth_hw), (*depth_hw, 3), np.uint8)
    depth = LazyFrames(depth_paths, reader, depth_hw, np.float32)
    names = [Path(frames[k]["file_path"]).stem for k in order]
    if len(set(names)) < len(names):
        names = [str(Path(frames[k]["file_path"]).with_suffix("")).replace("/", "_")
                 for k in order]
    return Scene(rgb=rgb, depth=depth, K=K, c2w=c2w, names=names, classes=classes,
                 name=folder.name, outdoor=False, source=str(path))
