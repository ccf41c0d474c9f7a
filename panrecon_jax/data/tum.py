"""TUM RGB-D sequences as published (Sturm et al. 2012): timestamped lists, associated here.

Sequence folder layout:
  rgb.txt, depth.txt     '# comment' lines, then 'timestamp path' per line (path relative to
                         the folder, e.g. rgb/1305031102.175304.png)
  groundtruth.txt        'timestamp tx ty tz qx qy qz qw': camera-to-world, OpenCV camera
                         axes, metres, quaternion scalar-last
  rgb/*.png, depth/*.png colour 640x480; depth uint16, 5000 units per metre, 0 = none
Each colour image is paired with the nearest depth image (one-to-one), and that depth frame
with the nearest ground-truth pose, both within `max_time_diff_s`; unpaired frames are
skipped with a warning. Frames are named by the colour file's stem (its timestamp).
Intrinsics are the published ones of the sequence's camera (freiburg1/2/3, from the folder
name), the ROS default with a warning when the name says none, or `intrinsics` when given.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from panrecon_jax.data import readers
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames, Scene

DEPTH_SCALE = 5000.0  # TUM depth PNG units per metre
# Published (fx, fy, cx, cy) of the TUM cameras (vision.in.tum.de/data/datasets/rgbd-dataset)
CAMERAS = {"1": (517.3, 516.5, 318.6, 255.3), "2": (520.9, 521.0, 325.1, 249.7),
           "3": (535.4, 539.2, 320.1, 247.6)}
ROS_DEFAULT = (525.0, 525.0, 319.5, 239.5)
DISTORTED = ("1", "2")  # cameras whose published distortion coefficients are non-zero
_CAMERA_IN_NAME = re.compile(r"(?:freiburg|fr)([123])(?![0-9])")


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """(timestamps float64 [N] seconds, paths [N]) of a TUM 'timestamp path' list."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: TUM list file not found (expected 'timestamp path' "
                                f"lines, as rgb.txt / depth.txt)")
    stamps, files = [], []
    for lineno, line in readers.text_lines(path, comment="#"):
        parts = line.split()
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise ValueError(f"{path}:{lineno}: expected 'timestamp path', got "
                             f"{line[:80]!r}") from None
        if len(parts) < 2:
            raise ValueError(f"{path}:{lineno}: expected 'timestamp path', got {line[:80]!r}")
        files.append(parts[1])
    if not stamps:
        raise ValueError(f"{path}: no 'timestamp path' lines")
    return np.asarray(stamps, np.float64), files


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps float64 [M], c2w float64 [M, 4, 4]) of a TUM groundtruth.txt."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: TUM ground-truth trajectory not found")
    rows = []
    for lineno, line in readers.text_lines(path, comment="#"):
        try:
            row = [float(v) for v in line.split()]
        except ValueError:
            row = []
        if len(row) != 8:
            raise ValueError(f"{path}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw' "
                             f"(8 numbers), got {line[:80]!r}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: no pose lines")
    rows = np.asarray(rows, np.float64)
    norms = np.linalg.norm(rows[:, 4:], axis=1)
    if not (norms > 1e-6).all():
        bad = int(np.flatnonzero(norms <= 1e-6)[0])
        raise ValueError(f"{path}: pose at t={rows[bad, 0]} has a zero quaternion")
    c2w = np.tile(np.eye(4), (len(rows), 1, 1))
    c2w[:, :3, :3] = Rotation.from_quat(rows[:, 4:]).as_matrix()  # x y z w order
    c2w[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], c2w


def nearest(query: np.ndarray, ref: np.ndarray, max_diff: float) -> np.ndarray:
    """int [len(query)]: index of the nearest `ref` time to each query time, -1 beyond max_diff."""
    order = np.argsort(ref, kind="stable")
    ts = ref[order]
    j = np.clip(np.searchsorted(ts, query), 1, len(ts) - 1) if len(ts) > 1 else np.zeros(
        len(query), np.int64)
    lo = np.maximum(j - 1, 0)
    pick = np.where(np.abs(ts[lo] - query) <= np.abs(ts[j] - query), lo, j)
    out = order[pick]
    return np.where(np.abs(ref[out] - query) <= max_diff, out, -1)


def associate(query: np.ndarray, ref: np.ndarray, max_diff: float) -> np.ndarray:
    """Like `nearest`, one-to-one: a ref time claimed by several queries keeps the closest."""
    match = nearest(query, ref, max_diff)
    diff = np.where(match >= 0, np.abs(ref[np.maximum(match, 0)] - query), np.inf)
    for r in np.unique(match[match >= 0]):
        claim = np.flatnonzero(match == r)
        if len(claim) > 1:
            match[np.delete(claim, np.argmin(diff[claim]))] = -1
    return match


def tum_intrinsics(folder: Path, intrinsics: Sequence[float]) -> np.ndarray:
    """K [3, 3]: `intrinsics` if given, else the camera named in the folder name, else ROS's."""
    if len(intrinsics):
        return readers.intrinsics_matrix(intrinsics, what="config.data.intrinsics")
    found = _CAMERA_IN_NAME.search(folder.resolve().name.lower())
    if found:
        if found.group(1) in DISTORTED:
            warnings.warn(f"{folder}: freiburg{found.group(1)} images have lens distortion "
                          f"(published coefficients non-zero) and it is not modelled here: "
                          f"undistort the images first for best geometry", stacklevel=3)
        return readers.intrinsics_matrix(CAMERAS[found.group(1)], what=str(folder))
    warnings.warn(f"{folder}: the folder name names no TUM camera (freiburg1/2/3 or fr1/2/3); "
                  f"using the ROS default intrinsics {ROS_DEFAULT} -- set data.intrinsics = "
                  f"(fx, fy, cx, cy) if you know them", stacklevel=3)
    return readers.intrinsics_matrix(ROS_DEFAULT, what=str(folder))


def load_tum(folder: str | Path, *, classes: ClassRegistry | None = None, frame_stride: int = 1,
             max_frames: int = 0, depth_scale: float = DEPTH_SCALE, depth_max: float = 0.0,
             max_time_diff_s: float = 0.02, intrinsics: Sequence[float] = ()) -> Scene:
    """A TUM RGB-D sequence folder as a lazy Scene (layout in the module docstring)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: TUM RGB-D sequence folder not found")
    if max_time_diff_s <= 0:
        raise ValueError(f"config.data.max_time_diff_s must be > 0 s, got {max_time_diff_s}")
    if depth_scale != DEPTH_SCALE:
        warnings.warn(f"{folder}: data.depth_scale={depth_scale}, but TUM depth PNGs hold "
                      f"{DEPTH_SCALE:g} units per metre (configs/tum.py sets it)", stacklevel=2)
    t_rgb, rgb_files = read_file_list(folder / "rgb.txt")
    t_depth, depth_files = read_file_list(folder / "depth.txt")
    t_pose, poses = read_trajectory(folder / "groundtruth.txt")
    to_depth = associate(t_rgb, t_depth, max_time_diff_s)
    to_pose = nearest(t_depth[np.maximum(to_depth, 0)], t_pose, max_time_diff_s)
    keep = np.flatnonzero((to_depth >= 0) & (to_pose >= 0))
    if not keep.size:
        raise ValueError(f"{folder}: no colour frame has a depth frame and a ground-truth pose "
                         f"within data.max_time_diff_s={max_time_diff_s} s (rgb {t_rgb[0]:.3f}.."
                         f"{t_rgb[-1]:.3f}, depth {t_depth.min():.3f}..{t_depth.max():.3f}, "
                         f"poses {t_pose.min():.3f}..{t_pose.max():.3f})")
    if keep.size < len(t_rgb):
        warnings.warn(f"{folder}: {len(t_rgb) - keep.size} of {len(t_rgb)} colour frames have "
                      f"no depth frame ({int(np.sum(to_depth < 0))}) or no pose within "
                      f"{max_time_diff_s} s; skipped", stacklevel=2)
    keep = keep[readers.frame_indices(len(keep), stride=frame_stride, max_frames=max_frames)]
    rgb_paths = [folder / rgb_files[i] for i in keep]
    depth_paths = [folder / depth_files[to_depth[i]] for i in keep]
    readers.require_files(rgb_paths + depth_paths, folder, "listed image files")
    hw = readers.image_hw(depth_paths[0])
    K = tum_intrinsics(folder, intrinsics)
    rgb = LazyFrames(rgb_paths, readers.ColorReader(*hw), (*hw, 3), np.uint8)
    depth = LazyFrames(depth_paths, readers.DepthPNGReader(depth_scale, depth_max), hw,
                       np.float32)
    names = [Path(rgb_files[i]).stem for i in keep]
    return Scene(rgb=rgb, depth=depth, K=K, c2w=poses[to_pose[keep]], names=names,
                 classes=classes, name=folder.name, outdoor=False, source=str(folder))
