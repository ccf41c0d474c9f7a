"""Per-file readers the dataset loaders hand to `LazyFrames`, and their small text parsers.

Every reader is a picklable callable `reader(path) -> array` so a loader keeps only paths in
memory. Images come out at the depth resolution H x W: colour is resized (area / linear),
labels nearest-neighbour. Depth is float32 metres, z-depth, 0 = no measurement. Errors name
the file and what was expected (never a bare OpenCV message).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames
from panrecon_jax.workdir import read_image


# ---- text files ---------------------------------------------------------------------------
def read_matrix(path: str | Path, shape: tuple[int, int], *, what: str = "matrix") -> np.ndarray:
    """float64 `shape` matrix from a whitespace text file (e.g. a 4x4 pose, a 3x3 K)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: {what} file must hold {shape[0]}x{shape[1]} numbers, "
                         f"found text that is not a number") from None
    if values.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: {what} file must hold {shape[0]}x{shape[1]} = "
                         f"{shape[0] * shape[1]} numbers, found {values.size}")
    return values.reshape(shape)


def read_rows(path: str | Path, width: int, *, what: str) -> np.ndarray:
    """float64 [rows, width]: one record of `width` numbers per non-empty line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = [float(v) for v in line.split()]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: {what}: expected {width} numbers, "
                             f"got {line.strip()[:80]!r}") from None
        if len(row) != width:
            raise ValueError(f"{path}:{lineno}: {what}: expected {width} numbers, got {len(row)}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: {what} file is empty")
    return np.asarray(rows, np.float64)


def numbered_files(folder: Path, pattern: str) -> dict[int, Path]:
    """{index: path} of the files in `folder` whose name matches `pattern` (one int group)."""
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: folder not found")
    rx = re.compile(pattern)
    out = {}
    for p in folder.iterdir():
        m = rx.fullmatch(p.name)
        if m:
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def frame_indices(n: int, *, stride: int = 1, max_frames: int = 0) -> np.ndarray:
    """int [M]: every `stride`-th of n frames, the first `max_frames` of those (0 = all)."""
    if stride < 1:
        raise ValueError(f"data.frame_stride must be >= 1, got {stride}")
    if max_frames < 0:
        raise ValueError(f"data.max_frames must be >= 0 (0 = all), got {max_frames}")
    idx = np.arange(0, n, stride)
    return idx[:max_frames] if max_frames else idx


def intrinsics_matrix(fx_fy_cx_cy: Sequence[float], *, what: str) -> np.ndarray:
    """K [3, 3] from (fx, fy, cx, cy) in pixels; `what` names the source in errors."""
    try:
        fx, fy, cx, cy = (float(v) for v in fx_fy_cx_cy)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected 4 numbers (fx, fy, cx, cy) in pixels, got "
                         f"{fx_fy_cx_cy!r}") from None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise ValueError(f"{what}: fx, fy must be > 0 and all finite, got {(fx, fy, cx, cy)}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """K [3, 3] of an image resized from src_hw to dst_hw (pixel-centre convention, as cv2)."""
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    K = np.asarray(K, np.float64).copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K


def ids_by_name(classes: ClassRegistry, names: Sequence[str]) -> np.ndarray:
    """int [len(names)]: our class id of each dataset class name (exact class name or prompt
    word, case-insensitive; no substring guesses), 0 where none matches."""
    words = {}
    for i, c in enumerate(classes.classes):
        for w in (c.name, *c.prompts):
            words.setdefault(w.strip().lower(), i + 1)
    return np.array([words.get(str(n).strip().lower(), 0) for n in names], dtype=np.int64)


def image_hw(path: Path) -> tuple[int, int]:
    """(H, W) of an image file, read once."""
    img = read_image(path, unchanged=True)
    return int(img.shape[0]), int(img.shape[1])


# ---- frame readers ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ColorReader:
    """uint8 RGB [H, W, 3] resized to (height, width)."""

    height: int
    width: int

    def __call__(self, path: Path) -> np.ndarray:
        img = read_image(path)
        if img.shape[:2] != (self.height, self.width):
            shrink = img.shape[0] > self.height
            img = cv2.resize(img, (self.width, self.height),
                             interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return img


@dataclasses.dataclass(frozen=True)
class DepthPNGReader:
    """float32 [H, W] metres from an integer depth PNG of `scale` units per metre."""

    scale: float = 1000.0
    depth_max: float = 0.0  # metres; beyond -> 0 (0 = keep all)
    invalid: int | None = None  # raw value meaning "no measurement" besides 0 (7-Scenes: 65535)

    def __call__(self, path: Path) -> np.ndarray:
        raw = read_image(path, unchanged=True)
        if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8, np.int32, np.float32):
            raise ValueError(f"{path}: depth must be a single-channel 16-bit PNG, got "
                             f"{raw.dtype} of shape {raw.shape}")
        depth = raw.astype(np.float32) / np.float32(self.scale)
        bad = ~np.isfinite(depth) | (depth < 0)
        if self.invalid is not None:
            bad |= raw == self.invalid
        if self.depth_max > 0:
            bad |= depth > self.depth_max
        depth[bad] = 0.0
        return depth


def lookup(table: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """table[ids] with ids outside the table mapped to 0."""
    ids = ids.astype(np.int64)
    ok = (ids >= 0) & (ids < len(table))
    return np.where(ok, table[np.where(ok, ids, 0)], 0)


def _read_label(path: Path, height: int, width: int) -> np.ndarray:
    raw = read_image(path, unchanged=True)
    if raw.ndim != 2:
        raise ValueError(f"{path}: label image must be single-channel (8 or 16 bit), "
                         f"got shape {raw.shape}")
    if raw.shape != (height, width):
        raw = cv2.resize(raw, (width, height), interpolation=cv2.INTER_NEAREST)
    return raw


@dataclasses.dataclass(frozen=True)
class SemanticReader:
    """uint16 [H, W] our class ids: raw dataset ids mapped through `table` (outside -> 0)."""

    table: np.ndarray  # int [R]: our id of raw id r
    height: int
    width: int

    def __call__(self, path: Path) -> np.ndarray:
        return lookup(self.table, _read_label(path, self.height, self.width)).astype(np.uint16)


@dataclasses.dataclass(frozen=True)
class InstanceReader:
    """uint16 [H, W] GT instance ids, 0 on stuff / unknown classes (read beside the semantics).

    `semantic_of` maps each instance file to its semantic file; `thing` is bool [C + 1].
    With `panoptic_base` > 0 the instance PNG holds class * base + id (KITTI-360: 1000) and
    pixels whose id part is 0 have no instance.
    """

    semantic_of: Mapping[Path, Path]
    semantic: SemanticReader
    thing: np.ndarray
    panoptic_base: int = 0

    def __call__(self, path: Path) -> np.ndarray:
        sem = self.semantic(self.semantic_of[Path(path)])
        raw = _read_label(path, self.semantic.height, self.semantic.width).astype(np.int64)
        keep = self.thing[sem] & (raw > 0)
        if self.panoptic_base:
            keep &= (raw >= self.panoptic_base) & (raw % self.panoptic_base > 0)
        if raw.max(initial=0) > np.iinfo(np.uint16).max:
            raise ValueError(f"{path}: instance ids above 65535 do not fit uint16")
        return np.where(keep, raw, 0).astype(np.uint16)


def label_stacks(sem_paths: Sequence[Path], inst_paths: Sequence[Path], table: np.ndarray,
                 thing: np.ndarray, hw: tuple[int, int], *, panoptic_base: int = 0):
    """(semantic, instance) LazyFrames uint16 [N, H, W] for paired label files."""
    sem = SemanticReader(np.asarray(table, np.int64), *hw)
    inst = InstanceReader(dict(zip(map(Path, inst_paths), map(Path, sem_paths))), sem,
                          np.asarray(thing, bool), panoptic_base)
    return (LazyFrames(sem_paths, sem, hw, np.uint16), LazyFrames(inst_paths, inst, hw, np.uint16))
