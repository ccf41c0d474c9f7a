"""The `Scene` container every loader returns, its validation, bounds and normalisation.

Shapes: N frames of H x W. `rgb` uint8 [N, H, W, 3]; `depth` float32 [N, H, W] metres
(z-depth, 0 = none); `K` float64 [N, 3, 3]; `c2w` float64 [N, 4, 4] OpenCV axes; optional
ground truth `semantic` / `instance` uint16 [N, H, W] (semantic ids in `classes`, instance 0 =
none, ids consistent across frames) and `gt_mesh` (a trimesh with vertex attributes
'semantic' and 'instance'). Frame stacks may be in-memory arrays or `LazyFrames`, which read
one file at a time so a 5,000-frame scene loads in bounded memory.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from panrecon_jax.data import camera
from panrecon_jax.data.classes import ClassRegistry


MIN_MEDIAN_DEPTH_M = 0.1  # a frame's median depth below this is a wrong depth scale


class FrameStack(Protocol):
    """Array-like of frames: len, shape, dtype, integer / index-array indexing."""

    shape: tuple[int, ...]
    dtype: Any

    def __len__(self) -> int: ...
    def __getitem__(self, index) -> np.ndarray: ...


class LazyFrames:
    """Frames read from files on demand; holds only the paths and a reader (paths may also
    be other keys the reader takes, e.g. frame indices: those are kept as they are)."""

    def __init__(self, paths: Sequence, reader: Callable[[Any], np.ndarray],
                 frame_shape: tuple[int, ...], dtype, *, tag: str = ""):
        self.paths = [Path(p) if isinstance(p, (str, os.PathLike)) else p for p in paths]
        self.tag = tag  # what map_frames applied last (so it is not applied again)
        self.reader = reader
        self.shape = (len(self.paths), *frame_shape)
        self.dtype = np.dtype(dtype)

    def __len__(self) -> int:
        return len(self.paths)

    def _read(self, i: int) -> np.ndarray:
        frame = np.asarray(self.reader(self.paths[i]))
        if frame.shape != self.shape[1:]:
            where = self.paths[i] if isinstance(self.paths[i], Path) else f"frame {self.paths[i]}"
            raise ValueError(f"{where}: frame has shape {frame.shape}, "
                             f"expected {self.shape[1:]} like the other frames")
        return frame.astype(self.dtype, copy=False)

    def __getitem__(self, index) -> np.ndarray:
        if isinstance(index, (int, np.integer)):
            return self._read(int(index))
        idx = np.arange(len(self))[index]
        out = np.empty((len(idx), *self.shape[1:]), self.dtype)  # filled in place: 1x peak memory
        for k, i in enumerate(idx):
            out[k] = self._read(int(i))
        return out

    def select(self, indices: Sequence[int]) -> "LazyFrames":
        return LazyFrames([self.paths[i] for i in indices], self.reader, self.shape[1:],
                          self.dtype, tag=self.tag)

    def map_frames(self, fn: Callable[[np.ndarray], np.ndarray], dtype, *,
                   tag: str = "") -> "LazyFrames":
        """The lazy stack of fn(frame) as `dtype` (fn keeps the frame's shape), read on demand;
        tag names fn for the caller (LazyFrames.tag)."""
        return LazyFrames(self.paths, lambda path: fn(self.reader(path)), self.shape[1:], dtype,
                          tag=tag)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def nbytes(self) -> int:
        """Bytes of the whole stack once read (as an array's nbytes)."""
        return int(np.prod(self.shape)) * self.dtype.itemsize

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out.astype(dtype) if dtype is not None else out


def select_frames(frames: FrameStack | None, indices: np.ndarray) -> FrameStack | None:
    if frames is None:
        return None
    if isinstance(frames, LazyFrames):
        return frames.select(indices)
    return np.asarray(frames)[indices]


@dataclasses.dataclass(frozen=True)
class SceneNorm:
    """x_n = (x - center) / scale lies in [-1, 1]^3 for every point of the scene box."""

    center: np.ndarray  # float [3], metres
    scale: float  # metres per normalised unit
    bounds_min: np.ndarray  # float [3], metres
    bounds_max: np.ndarray  # float [3], metres

    def to_normalized(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) - self.center) / self.scale

    def to_world(self, x_n: np.ndarray) -> np.ndarray:
        return np.asarray(x_n) * self.scale + self.center

    def to_json(self) -> dict:
        return {"center": self.center.tolist(), "scale": float(self.scale),
                "bounds_min": self.bounds_min.tolist(), "bounds_max": self.bounds_max.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "SceneNorm":
        return cls(np.asarray(d["center"], np.float64), float(d["scale"]),
                   np.asarray(d["bounds_min"], np.float64), np.asarray(d["bounds_max"], np.float64))


def box_frames(num_frames: int, max_frames: int = 200) -> np.ndarray:
    """int [<= max_frames]: the frames whose depth bounds a scene (evenly spread, sorted)."""
    return np.unique(np.linspace(0, num_frames - 1,
                                 min(num_frames, max_frames)).round().astype(int))


def depth_points(depth: FrameStack, K: np.ndarray, c2w: np.ndarray, frames: Sequence[int], *,
                 stride: int = 4) -> np.ndarray:
    """World points float64 [M, 3] back-projected from depth [N, H, W] m of `frames` only."""
    pts = [camera.backproject(depth[int(i)], K[i], c2w[i], stride=stride) for i in frames]
    # + 0.0: no -0.0, whose order against +0.0 a sort may pick either way (bit-exact boxes)
    return np.concatenate(pts) + 0.0 if pts else np.zeros((0, 3))


def trimmed_bounds(pts: np.ndarray, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """float64 [3] each: the `trim` and 100 - `trim` percentiles of pts [M, 3] m per axis."""
    return np.percentile(pts, trim, axis=0), np.percentile(pts, 100 - trim, axis=0)


def box_norm(lo: np.ndarray, hi: np.ndarray, c2w: np.ndarray, *, margin: float = 0.1) -> SceneNorm:
    """The SceneNorm of points bounded by lo, hi float [3] m and the cameras c2w [N, 4, 4],
    padded by `margin` of the longest side (a cube, so cells stay cubic in metres)."""
    cams = np.asarray(c2w)[:, :3, 3]
    lo = np.minimum(lo, cams.min(0))
    hi = np.maximum(hi, cams.max(0))
    center = (lo + hi) / 2
    scale = float((hi - lo).max() / 2 * (1 + margin))
    return SceneNorm(center, scale, lo, hi)


@dataclasses.dataclass
class Scene:
    """Posed RGB-D frames of one scene, with optional ground truth (see module docstring)."""

    rgb: FrameStack
    depth: FrameStack
    K: np.ndarray
    c2w: np.ndarray
    names: list[str]
    classes: ClassRegistry | None = None
    semantic: FrameStack | None = None
    instance: FrameStack | None = None
    gt_mesh: Any = None
    name: str = "scene"
    outdoor: bool = False
    source: str = ""  # where it came from (a path or a generator), for error messages
    # Evaluation-only ground truth (docs/conventions.md): exact poses float64 [N, 4, 4] and
    # exact z-depth [N, H, W] where c2w / depth carry simulated sensor error; None = c2w and
    # depth are exact. No training stage may read them.
    gt_c2w: np.ndarray | None = None
    gt_depth: FrameStack | None = None
    # Held-out views off the training path (other heights and headings), scored separately;
    # never trained on and never used to bound the scene.
    offpath: "Scene | None" = None
    validate: dataclasses.InitVar[bool] = True

    def __post_init__(self, validate: bool):
        self.K = np.asarray(self.K, np.float64)
        self.c2w = np.asarray(self.c2w, np.float64)
        self.names = [str(n) for n in self.names]
        if self.K.ndim == 2:
            self.K = np.broadcast_to(self.K, (len(self.names), 3, 3)).copy()
        if validate:
            self._check_shapes()
            self._drop_bad_poses()
            self._check_depth()

    # ---- validation -------------------------------------------------------------------
    def _where(self) -> str:
        return f"scene {self.name!r}" + (f" ({self.source})" if self.source else "")

    def _check_shapes(self) -> None:
        n = len(self.names)
        if n == 0:
            raise ValueError(f"{self._where()}: no frames")
        rs, ds = tuple(self.rgb.shape), tuple(self.depth.shape)
        if len(rs) != 4 or rs[3] != 3:
            raise ValueError(f"{self._where()}: rgb must be [N, H, W, 3], got {rs}")
        if np.dtype(self.rgb.dtype) != np.uint8:
            raise ValueError(f"{self._where()}: rgb must be uint8, got {self.rgb.dtype}")
        if len(ds) != 3 or ds != rs[:3]:
            raise ValueError(f"{self._where()}: depth must be [N, H, W] = {rs[:3]}, got {ds}")
        if rs[0] != n:
            raise ValueError(f"{self._where()}: {rs[0]} frames but {n} frame names")
        if self.K.shape != (n, 3, 3):
            raise ValueError(f"{self._where()}: K must be [N, 3, 3] = {(n, 3, 3)}, got {self.K.shape}")
        if self.c2w.shape != (n, 4, 4):
            raise ValueError(f"{self._where()}: c2w must be [N, 4, 4] = {(n, 4, 4)}, "
                             f"got {self.c2w.shape}")
        dets = np.linalg.det(self.K)
        bad = np.flatnonzero(~np.isfinite(dets) | (np.abs(dets) < 1e-12))
        if bad.size:
            raise ValueError(f"{self._where()}: K is not invertible (a zero focal length?) for "
                             f"{bad.size} frames {[self.names[i] for i in bad[:10]]}; check the "
                             f"intrinsics")
        for label, stack in (("semantic", self.semantic), ("instance", self.instance)):
            if stack is not None and tuple(stack.shape) != ds:
                raise ValueError(f"{self._where()}: {label} labels must be {ds}, got {stack.shape}")

    def _drop_bad_poses(self) -> None:
        finite = np.isfinite(self.c2w).all(axis=(1, 2))
        R = np.where(finite[:, None, None], self.c2w[:, :3, :3], np.eye(3))
        ortho = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) < 1e-3
        det_ok = np.abs(np.linalg.det(R) - 1.0) < 1e-3
        last_row = np.abs(np.where(finite[:, None], self.c2w[:, 3], 0) - [0, 0, 0, 1]).max(1) < 1e-6
        rigid = finite & ortho & det_ok & last_row
        nonfinite = np.flatnonzero(~finite)
        if nonfinite.size:
            warnings.warn(f"{self._where()}: dropping {nonfinite.size} frames whose pose is not "
                          f"finite: {[self.names[i] for i in nonfinite[:20]]}"
                          + (" ..." if nonfinite.size > 20 else ""), stacklevel=3)
        nonrigid = np.flatnonzero(finite & ~rigid)
        if nonrigid.size:
            raise ValueError(f"{self._where()}: poses are not rigid camera-to-world transforms "
                             f"(rotation not orthonormal with det 1, or last row not 0 0 0 1) "
                             f"for frames {[self.names[i] for i in nonrigid[:10]]}")
        if nonfinite.size:
            keep = np.flatnonzero(finite)
            if keep.size == 0:
                raise ValueError(f"{self._where()}: no frame has a finite pose")
            self._take(keep)

    def _check_depth(self, max_checked: int = 64) -> None:
        n = len(self.names)
        idx = np.unique(np.linspace(0, n - 1, min(n, max_checked)).round().astype(int))
        limit = 200.0 if self.outdoor else 20.0
        empty, far, near = [], [], []
        for i in idx:
            d = np.asarray(self.depth[int(i)], np.float32)
            valid = np.isfinite(d) & (d > 0)
            if not valid.any():
                empty.append(self.names[i])
            elif np.median(d[valid]) > limit:
                far.append((self.names[i], float(np.median(d[valid]))))
            elif np.median(d[valid]) < MIN_MEDIAN_DEPTH_M:
                near.append((self.names[i], float(np.median(d[valid]))))
        if len(empty) == len(idx):
            raise ValueError(f"{self._where()}: no valid depth pixel in any of {len(idx)} frames "
                             f"checked (all zero or beyond data.depth_max)")
        if near:
            raise ValueError(f"{self._where()}: median depth {near[0][1]:.3f} m in frame "
                             f"{near[0][0]!r} is below {MIN_MEDIAN_DEPTH_M} m; the depth scale "
                             f"is likely wrong (config.data.depth_scale = raw units per metre)")
        if empty:
            warnings.warn(f"{self._where()}: frames with no valid depth pixel: {empty[:20]}",
                          stacklevel=3)
        if far:
            med = far[0][1]
            hint = (" -- this looks like millimetres read as metres (divide by 1000)"
                    if med > 200 else "")
            raise ValueError(f"{self._where()}: median depth {med:.1f} m in frame {far[0][0]!r} "
                             f"is above {limit:.0f} m for an {'outdoor' if self.outdoor else 'indoor'}"
                             f" scene; the depth scale is likely wrong{hint}")

    def _take(self, keep: np.ndarray) -> None:
        self.rgb = select_frames(self.rgb, keep)
        self.depth = select_frames(self.depth, keep)
        self.semantic = select_frames(self.semantic, keep)
        self.instance = select_frames(self.instance, keep)
        self.gt_depth = select_frames(self.gt_depth, keep)
        self.K = self.K[keep]
        self.c2w = self.c2w[keep]
        if self.gt_c2w is not None:
            self.gt_c2w = np.asarray(self.gt_c2w, np.float64)[keep]
        self.names = [self.names[i] for i in keep]

    # ---- access -------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return len(self.names)

    @property
    def height(self) -> int:
        return int(self.depth.shape[1])

    @property
    def width(self) -> int:
        return int(self.depth.shape[2])

    @property
    def eval_c2w(self) -> np.ndarray:
        """Exact poses for evaluation (culling, GT mesh): gt_c2w where the sensor drifted."""
        return self.c2w if self.gt_c2w is None else self.gt_c2w

    def eval_depth(self, i: int) -> np.ndarray:
        """Exact z-depth float32 [H, W] of frame i for evaluation (gt_depth where noisy)."""
        stack = self.depth if self.gt_depth is None else self.gt_depth
        return np.asarray(stack[i], np.float32)

    @property
    def has_labels(self) -> bool:
        return self.semantic is not None and self.instance is not None

    def select(self, indices: Sequence[int]) -> "Scene":
        """A new Scene of the given frames (lazy stacks stay lazy)."""
        out = dataclasses.replace(self, validate=False)
        out._take(np.asarray(indices, dtype=np.int64))
        return out

    def split(self, test_every: int) -> tuple[np.ndarray, np.ndarray]:
        """(train, test) frame indices: every `test_every`-th frame is held out (0 = none)."""
        idx = np.arange(self.num_frames)
        if test_every <= 0:
            return idx, idx[:0]
        test = idx[test_every // 2::test_every]
        return np.setdiff1d(idx, test), test

    def points(self, *, stride: int = 4, max_frames: int = 200) -> np.ndarray:
        """World points float64 [M, 3] back-projected from (a sample of) the depth maps."""
        return depth_points(self.depth, self.K, self.c2w, box_frames(self.num_frames, max_frames),
                            stride=stride)

    def normalization(self, *, margin: float = 0.1, stride: int = 4, max_frames: int = 200,
                      trim: float = 0.05) -> SceneNorm:
        """The box of back-projected depth (trimmed `trim`% each side) and cameras, padded."""
        pts = self.points(stride=stride, max_frames=max_frames)
        if len(pts) == 0:
            raise ValueError(f"{self._where()}: no valid depth in any frame; cannot bound the scene")
        return box_norm(*trimmed_bounds(pts, trim), self.c2w, margin=margin)
