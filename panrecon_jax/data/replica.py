"""Replica sequences as rendered by Semantic-NeRF (Zhi et al. 2021), with 2D labels.

Folder layout (frame i = 0 .. N-1):
  traj_w_c.txt                          one 4x4 camera-to-world per line (16 numbers); these
                                        renders already use OpenCV camera axes (x right, y down,
                                        z forward), so poses are taken as they are
  rgb/rgb_{i}.png, depth/depth_{i}.png  RGB and uint16 depth (`depth_scale` units per metre)
  semantic_class/semantic_class_{i}.png, semantic_instance/semantic_instance_{i}.png   optional
Intrinsics follow from the renders' 90 degree horizontal field of view:
fx = fy = W / (2 tan 45 deg), cx = (W - 1) / 2, cy = (H - 1) / 2.
The semantic_class ids index a list of class names (`label_names`, id 0 = void) which is
mapped onto our classes by name; with no names, `raw_labels` keeps the ids as our ids.

Replica as NICE-SLAM publishes it (`load_replica_nice`; `load_replica` switches to it when
the folder has traj.txt and results/ but no traj_w_c.txt):
  traj.txt                              one 4x4 camera-to-world per line (16 numbers), OpenCV
                                        camera axes (NICE-SLAM flips y, z itself on load)
  results/frame{i:06d}.jpg, results/depth{i:06d}.png   RGB and uint16 depth
  cam_params.json                       {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}
                                        in the sequence folder or one above (NICE-SLAM ships
                                        it in Replica/); scale = depth units per metre (6553.5)
Frames are named by the colour file's stem (frame000000).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from panrecon_jax.data import readers
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames, Scene
from panrecon_jax.workdir import read_json

HFOV_DEG = 90.0


def replica_intrinsics(height: int, width: int) -> np.ndarray:
    """K [3, 3] of Semantic-NeRF's Replica renders (90 degree horizontal field of view)."""
    f = width / (2.0 * np.tan(np.deg2rad(HFOV_DEG) / 2))
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def _label_table(classes: ClassRegistry, label_names: Sequence[str], raw_labels: bool,
                 folder: Path) -> np.ndarray | None:
    if label_names:
        return readers.ids_by_name(classes, label_names)
    if raw_labels:
        return np.arange(classes.num_classes + 1)
    warnings.warn(f"{folder}: semantic_class/ found but config.data.label_names is empty and "
                  f"config.data.raw_labels is False; labels are skipped", stacklevel=3)
    return None


def _posed_frame_files(folder: Path, trajectory: str,
                       streams: Sequence[tuple[str, str, str]], *, frame_stride: int,
                       max_frames: int) -> tuple[np.ndarray, list[dict[int, Path]],
                                                 np.ndarray, tuple[int, int]]:
    """(poses [N, 16], each stream's {index: path}, selected ids [M], depth (H, W)): one file
    per pose checked, so a missing or extra frame is named before anything is read.

    streams: (subfolder, file regex with one int group, expected names with a `{last}` field).
    """
    poses = readers.read_rows(folder / trajectory, 16,
                              what="trajectory (one 4x4 camera-to-world per line)")
    files = [readers.numbered_files(folder / subfolder, pattern)
             for subfolder, pattern, _ in streams]
    for (subfolder, _, expected_names), got in zip(streams, files):
        if list(got) != list(range(len(poses))):
            raise ValueError(f"{folder}: {trajectory} has {len(poses)} poses, so {subfolder}/ "
                             f"must hold {expected_names.format(last=len(poses) - 1)}; found "
                             f"{len(got)} files (first ids {list(got)[:5]})")
    ids = np.arange(len(poses))[readers.frame_indices(len(poses), stride=frame_stride,
                                                      max_frames=max_frames)]
    return poses, files, ids, readers.image_hw(files[-1][ids[0]])


def load_replica(path: str | Path, scene: str = "", *, classes: ClassRegistry | None = None,
                 label_names: Sequence[str] = (), raw_labels: bool = False,
                 frame_stride: int = 1, max_frames: int = 0, depth_scale: float = 1000.0,
                 depth_max: float = 0.0, intrinsics: Sequence[float] = ()) -> Scene:
    """Semantic-NeRF Replica sequence `path/scene` (or `path` if scene is '') as a lazy Scene."""
    folder = Path(path) / scene if scene else Path(path)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: Replica sequence folder not found")
    if (not (folder / "traj_w_c.txt").is_file() and (folder / "traj.txt").is_file()
            and (folder / "results").is_dir()):
        return load_replica_nice(folder, classes=classes, frame_stride=frame_stride,
                                 max_frames=max_frames, depth_max=depth_max,
                                 intrinsics=intrinsics)
    poses, (rgb_files, depth_files), ids, hw = _posed_frame_files(
        folder, "traj_w_c.txt",
        [("rgb", r"rgb_(\d+)\.png", "rgb_0 .. rgb_{last}.png"),
         ("depth", r"depth_(\d+)\.png", "depth_0 .. depth_{last}.png")],
        frame_stride=frame_stride, max_frames=max_frames)
    rgb = LazyFrames([rgb_files[i] for i in ids], readers.ColorReader(*hw), (*hw, 3), np.uint8)
    depth = LazyFrames([depth_files[i] for i in ids],
                       readers.DepthPNGReader(depth_scale, depth_max), hw, np.float32)

    semantic = instance = None
    if (folder / "semantic_class").is_dir() and classes is not None:
        table = _label_table(classes, label_names, raw_labels, folder)
        if table is not None:
            sem_paths = [folder / "semantic_class" / f"semantic_class_{i}.png" for i in ids]
            inst_paths = [folder / "semantic_instance" / f"semantic_instance_{i}.png" for i in ids]
            lacking = [str(p.relative_to(folder)) for p in sem_paths + inst_paths
                       if not p.is_file()]
            if lacking:
                raise FileNotFoundError(f"{folder}: {len(lacking)} label files missing for the "
                                        f"selected frames: {lacking[:10]}")
            semantic, instance = readers.label_stacks(sem_paths, inst_paths, table,
                                                      classes.thing_mask(), hw)
    K = (readers.intrinsics_matrix(intrinsics, what="config.data.intrinsics")
         if len(intrinsics) else replica_intrinsics(*hw))
    return Scene(rgb=rgb, depth=depth, K=K,
                 c2w=poses[ids].reshape(-1, 4, 4), names=[str(i) for i in ids], classes=classes,
                 semantic=semantic, instance=instance, name=scene or folder.name,
                 outdoor=False, source=str(folder))


def _nice_camera(folder: Path) -> tuple[Path, dict]:
    """(path, {"w", "h", "fx", "fy", "cx", "cy", "scale"}) of NICE-SLAM's cam_params.json."""
    for d in (folder, folder.parent):
        path = d / "cam_params.json"
        if path.is_file():
            cam = read_json(path)
            cam = cam.get("camera") if isinstance(cam, dict) else None
            keys = ("w", "h", "fx", "fy", "cx", "cy", "scale")
            if not isinstance(cam, dict) or not set(keys) <= set(cam):
                raise ValueError(f"{path}: expected {{\"camera\": {{{', '.join(keys)}}}}}")
            return path, cam
    raise FileNotFoundError(f"{folder}: cam_params.json not found here or one level up "
                            f"(NICE-SLAM's Replica download has it in Replica/)")


def load_replica_nice(folder: str | Path, *, classes: ClassRegistry | None = None,
                      frame_stride: int = 1, max_frames: int = 0, depth_max: float = 0.0,
                      intrinsics: Sequence[float] = ()) -> Scene:
    """A NICE-SLAM Replica sequence folder (layout in the module docstring) as a lazy Scene."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: Replica (NICE-SLAM) sequence folder not found")
    cam_path, cam = _nice_camera(folder)
    poses, (rgb_files, depth_files), ids, hw = _posed_frame_files(
        folder, "traj.txt",
        [("results", r"frame(\d+)\.(?:jpg|png)", "frame000000 .. frame{last:06d}"),
         ("results", r"depth(\d+)\.png", "depth000000 .. depth{last:06d}")],
        frame_stride=frame_stride, max_frames=max_frames)
    scale = float(cam["scale"])
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"{cam_path}: camera.scale must be > 0 (depth units per metre), "
                         f"got {scale}")
    if len(intrinsics):
        K = readers.intrinsics_matrix(intrinsics, what="config.data.intrinsics")
    else:
        K = readers.intrinsics_matrix([cam[k] for k in ("fx", "fy", "cx", "cy")],
                                      what=str(cam_path))
        K = readers.scale_intrinsics(K, (int(cam["h"]), int(cam["w"])), hw)
    rgb = LazyFrames([rgb_files[i] for i in ids], readers.ColorReader(*hw), (*hw, 3), np.uint8)
    depth = LazyFrames([depth_files[i] for i in ids],
                       readers.DepthPNGReader(scale, depth_max), hw, np.float32)
    return Scene(rgb=rgb, depth=depth, K=K, c2w=poses[ids].reshape(-1, 4, 4),
                 names=[rgb_files[i].stem for i in ids], classes=classes,
                 name=folder.name, outdoor=False, source=str(folder))
