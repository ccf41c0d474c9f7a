"""Training frames and the ray batcher: on the device inside the jitted step, or on the host.

`TrainData` holds host arrays of the training frames (built from a Scene, plus stage 2's
labels and features); `to_device` turns it into `DeviceData`, a pytree of compact device
arrays (uint8 rgb, float32 depth, uint16 labels, float16 features). `sample_batch` draws the
configured number of rays uniformly over all pixels of all frames with a jax key, so no
host transfer happens per step and every batch has the same shape. With sparse depth
(LiDAR) a fixed number of them (config.train.depth_ray_share) is drawn from the pixels
that have depth instead, so the geometry losses see more than the few percent of rays that
a uniform draw gives them. Frames larger than
config.train.device_frames_gib stay on the host instead (memory-mapped for long scenes) and
`sample_batch_host` gathers the same batch for the same key there (frames_on_host).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.data.scene import LazyFrames, select_frames
from panrecon_jax.field.rays import Rays, camera_rays
from panrecon_jax.field.losses import class_weights
from panrecon_jax.streaming import (checked_frames, frames_bincount, frames_max, release_pages,
                                    save_npy_frames)


def clean_depth(depth) -> np.ndarray:
    """float32 depth m with non-finite and non-positive values set to 0 (= none)."""
    depth = np.asarray(depth, np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def stack_frames(n: int, read: Callable[[int], np.ndarray], dtype,
                 path: str | Path | None = None) -> np.ndarray:
    """[n, ...] stack of read(0..n-1), filled one frame at a time (peak: the stack and one
    frame, not a list of all of them beside it). path: written there as .npy a frame at a
    time (streaming.save_npy_frames) and returned memory-mapped read-only."""
    if path is not None:
        save_npy_frames(path, n, read, dtype)
        return np.load(path, mmap_mode="r")
    frames = checked_frames(n, read, dtype, "stack_frames")
    first = next(frames)
    out = np.empty((n, *first.shape), dtype)
    out[0] = first
    for k, frame in enumerate(frames, start=1):
        out[k] = frame
    return out


@dataclasses.dataclass
class TrainData:
    """Training frames on the host (N frames of H x W)."""

    rgb: np.ndarray  # uint8 [N, H, W, 3]
    depth: np.ndarray  # float32 [N, H, W] metres z-depth, 0 = none
    K: np.ndarray  # float [N, 3, 3]
    c2w: np.ndarray  # float [N, 4, 4] OpenCV camera-to-world, metres
    names: list[str] = dataclasses.field(default_factory=list)
    semantic: np.ndarray | None = None  # uint16 [N, H, W], 0 = unknown, 1..C
    instance: np.ndarray | None = None  # uint16 [N, H, W], 0 = none, global ids 1..N
    features: np.ndarray | None = None  # float16 [N, h, w, D] low-resolution feature maps
    _depth_pixels: np.ndarray | None = dataclasses.field(default=None, init=False, repr=False,
                                                         compare=False)  # depth_pixels' cache

    def __post_init__(self):
        # asany: a memmap stays one (no copy); a loader's LazyFrames stays lazy (read on use:
        # a multi-host run reads only its own frames, train/distributed.py)
        self.rgb = self.rgb if isinstance(self.rgb, LazyFrames) else np.asanyarray(self.rgb)
        # a memmap (from_scene's cache_dir) was cleaned as it was written: not copied here
        mapped = isinstance(self.depth, np.memmap) and self.depth.dtype == np.float32
        if isinstance(self.depth, LazyFrames):  # cleaned as each frame is read, once
            if self.depth.tag != "clean_depth":
                self.depth = self.depth.map_frames(clean_depth, np.float32, tag="clean_depth")
        elif not mapped:
            self.depth = clean_depth(self.depth)
        self.K = np.asarray(self.K, np.float64)
        self.c2w = np.asarray(self.c2w, np.float64)
        n = self.rgb.shape[0]
        if self.rgb.ndim != 4 or self.rgb.shape[-1] != 3 or self.rgb.dtype != np.uint8:
            raise ValueError(f"TrainData.rgb must be uint8 [N, H, W, 3], got "
                             f"{self.rgb.dtype} {self.rgb.shape}")
        if self.depth.shape != self.rgb.shape[:3]:
            raise ValueError(f"TrainData.depth must be [N, H, W] = {self.rgb.shape[:3]}, "
                             f"got {self.depth.shape}")
        if self.K.shape != (n, 3, 3) or self.c2w.shape != (n, 4, 4):
            raise ValueError(f"TrainData.K must be [{n}, 3, 3] and c2w [{n}, 4, 4], got "
                             f"{self.K.shape} and {self.c2w.shape}")
        for name in ("semantic", "instance"):
            arr = getattr(self, name)
            if arr is not None:
                arr = arr if isinstance(arr, LazyFrames) else np.asanyarray(arr)
                if arr.shape != self.depth.shape:
                    raise ValueError(f"TrainData.{name} must be [N, H, W] = {self.depth.shape}, "
                                     f"got {arr.shape}")
                if not isinstance(arr, LazyFrames):
                    arr = arr.astype(np.uint16, copy=False)
                elif arr.dtype != np.uint16:
                    arr = arr.map_frames(np.asarray, np.uint16)  # LazyFrames casts on the read
                setattr(self, name, arr)
        if self.features is not None:
            f = np.asanyarray(self.features)
            if f.ndim != 4 or f.shape[0] != n:
                raise ValueError(f"TrainData.features must be [N, h, w, D] with N = {n}, "
                                 f"got {f.shape}")
            self.features = f.astype(np.float16, copy=False)

    @classmethod
    def from_scene(cls, scene, indices=None, *, cache_dir: str | Path | None = None,
                   lazy: bool = False) -> "TrainData":
        """The frames `indices` (default: all) of a Scene, read into memory, or with
        cache_dir streamed a frame at a time into cache_dir/rgb.npy, depth.npy and
        memory-mapped from there (a long scene's frames are never all in memory), or with
        lazy the loader's LazyFrames kept lazy (in-memory stacks are indexed as before)."""
        idx = np.arange(scene.num_frames) if indices is None else np.asarray(indices, np.int64)
        names = [scene.names[i] for i in idx]
        if lazy:
            return cls(rgb=select_frames(scene.rgb, idx), depth=select_frames(scene.depth, idx),
                       K=scene.K[idx], c2w=scene.c2w[idx], names=names)
        if cache_dir is None:
            return cls(rgb=np.asarray(scene.rgb[idx]),
                       depth=np.asarray(scene.depth[idx], np.float32),
                       K=scene.K[idx], c2w=scene.c2w[idx], names=names)
        cache_dir = Path(cache_dir)
        rgb = stack_frames(len(idx), lambda k: scene.rgb[int(idx[k])], np.uint8,
                           cache_dir / "rgb.npy")
        depth = stack_frames(len(idx), lambda k: clean_depth(scene.depth[int(idx[k])]),
                             np.float32, cache_dir / "depth.npy")
        return cls(rgb=rgb, depth=depth, K=scene.K[idx], c2w=scene.c2w[idx], names=names)

    def with_labels(self, semantic: np.ndarray, instance: np.ndarray,
                    features: np.ndarray | None = None) -> "TrainData":
        """A copy carrying stage 2's corrected semantic / global instance maps and features."""
        return dataclasses.replace(self, semantic=semantic, instance=instance, features=features)

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    def depth_pixels(self) -> np.ndarray:
        """int32 [M] flat indices into [N, H, W] of the pixels with depth, read a frame at a
        time (memory-mapped depth stays on disk); cached."""
        if self._depth_pixels is None:
            self._depth_pixels = self._depth_pixels_in(0, self.num_frames)
        return self._depth_pixels

    def _depth_pixels_in(self, start: int, stop: int) -> np.ndarray:
        """depth_pixels of frames [start, stop) only (indices still into all N frames)."""
        n, h, w = self.depth.shape
        if n * h * w >= 2**31:
            raise ValueError(f"TrainData: {n} frames of {h}x{w} exceed int32 pixel indices")
        parts = [np.flatnonzero(np.asarray(self.depth[k]) > 0).astype(np.int32) + k * h * w
                 for k in range(start, stop)]
        release_pages(self.depth)
        return np.concatenate(parts) if parts else np.zeros(0, np.int32)

    def summary(self, frames: slice = slice(None), *, num_classes: int = 0,
                counts: bool = False, depth_pixels: bool = False) -> "FrameSummary":
        """What the checks and the draws read from the frames `frames` (default all): their
        label id maxima, label pixels per class id (counts, at least num_classes long) and
        pixels with depth (depth_pixels); a multi-host run sums those of its processes."""
        start, stop, _ = frames.indices(self.num_frames)
        whole = (start, stop) == (0, self.num_frames)

        def part(stack):
            if whole:
                return stack
            return stack.select(range(start, stop)) if isinstance(stack, LazyFrames) \
                else stack[start:stop]

        top_class = top_instance = 0
        per_class = None
        if self.has_labels:
            if counts:
                per_class = frames_bincount(part(self.semantic), minlength=num_classes)
                top_class = int(np.flatnonzero(per_class).max(initial=0))
            else:
                top_class = frames_max(part(self.semantic))
            top_instance = frames_max(part(self.instance))
        pixels = None
        if depth_pixels:
            pixels = self.depth_pixels() if whole else self._depth_pixels_in(start, stop)
        return FrameSummary(top_class, top_instance, per_class, pixels)

    @property
    def has_labels(self) -> bool:
        return self.semantic is not None and self.instance is not None

    @property
    def frame_gib(self) -> float:
        """GiB the per-pixel arrays (rgb, depth, labels, features) take as device arrays."""
        arrays = (self.rgb, self.depth, self.semantic, self.instance, self.features)
        return sum(a.nbytes for a in arrays if a is not None) / 2**30

    def to_device(self, norm, *, thing_mask: np.ndarray | None = None,
                  num_instances: int | None = None, depth_pixels: bool = False) -> "DeviceData":
        """Device arrays for the step; thing_mask bool [C + 1] (ClassRegistry.thing_mask()).

        num_instances: instance slots incl. 0; ids at or above it are an error here rather
        than a silent wrong target later. depth_pixels: see host_arrays.
        """
        return jax.tree.map(jnp.asarray, self.host_arrays(norm, thing_mask=thing_mask,
                                                          num_instances=num_instances,
                                                          depth_pixels=depth_pixels))

    def host_arrays(self, norm, *, thing_mask: np.ndarray | None = None,
                    num_instances: int | None = None, depth_pixels: bool = False,
                    class_balance: tuple[float, float] | None = None,
                    summary: "FrameSummary | None" = None) -> "DeviceData":
        """The checked DeviceData as host numpy arrays (to_device's arguments), so a multi-host
        run can place each process's share of the frames itself (train/distributed.py).
        depth_pixels: also the flat indices of the pixels with depth (depth_ray_share > 0).
        class_balance: (power, max_weight) of the semantic loss's class weights from all
        frames' label counts (field/losses.class_weights); None or power 0: no weights.
        summary: `self.summary(...)` of every frame, read once (default: read here), or
        a multi-host run's sum of its processes' (distributed.frame_summary)."""
        balanced = class_balance is not None and class_balance[0] > 0
        if self.has_labels and thing_mask is None:
            raise ValueError("TrainData.to_device: labels need the registry's thing_mask")
        if summary is None:
            summary = self.summary(num_classes=0 if thing_mask is None else len(thing_mask),
                                   counts=balanced and self.has_labels,
                                   depth_pixels=depth_pixels)
        counts = summary.counts if balanced else None  # label pixels per class id: weights
        if self.has_labels:
            thing_mask = np.asarray(thing_mask, bool)
            top = summary.top_class
            if top >= thing_mask.shape[0]:
                raise ValueError(f"TrainData.semantic has class id {top} but the registry has "
                                 f"only {thing_mask.shape[0] - 1} classes")
            top_id = summary.top_instance
            if num_instances is not None and top_id >= num_instances:
                raise ValueError(f"TrainData.instance has id {top_id} but the "
                                 f"field has {num_instances} instance slots (ids 0.."
                                 f"{num_instances - 1}); raise config.field.max_instances")
        weight = None if counts is None else class_weights(
            counts[:thing_mask.shape[0]], power=class_balance[0], max_weight=class_balance[1])
        return DeviceData(
            rgb=self.rgb, depth=self.depth,
            K=np.asarray(self.K, np.float32), c2w=np.asarray(self.c2w, np.float32),
            center=np.asarray(norm.center, np.float32),
            scale=np.asarray(norm.scale, np.float32),
            semantic=self.semantic, instance=self.instance, features=self.features,
            is_thing=None if thing_mask is None else np.asarray(thing_mask),
            depth_pixels=summary.depth_pixels if depth_pixels else None, class_weight=weight)


class FrameSummary(NamedTuple):
    """What the label checks, the class weights and the depth-ray draw read from the frames."""

    top_class: int  # the largest semantic id (0 without labels)
    top_instance: int  # the largest instance id
    counts: np.ndarray | None  # int64 [>= C + 1] labelled pixels per class id, or None
    depth_pixels: np.ndarray | None  # int32 [M] flat [N, H, W] indices with depth, or None


def depth_rays(config) -> int:
    """Rays of each batch drawn from the pixels with depth: config.train.batch_rays x
    depth_ray_share, rounded (0 = a uniform draw over all pixels)."""
    t = config.train
    return int(round(int(t.batch_rays) * float(t.depth_ray_share)))


def frames_gib(n: int, height: int, width: int, *, labels: bool = False,
               features: np.ndarray | None = None) -> float:
    """TrainData.frame_gib of n frames of height x width before reading them (uint8 rgb,
    float32 depth, uint16 semantic + instance with labels, features as stored)."""
    per_pixel = 3 + 4 + (4 if labels else 0)
    return (n * height * width * per_pixel
            + (0 if features is None else features.size * 2)) / 2**30  # float16 features


def frames_on_host(config, gib: float) -> bool:
    """Whether training frames of `gib` GiB stay on the host, each step's rays gathered there
    (config.train.device_frames_gib; a multi-host run always places them on its devices)."""
    return not bool(config.train.distributed) and gib > float(config.train.device_frames_gib)


class DeviceData(NamedTuple):
    """The training frames as device arrays (a pytree argument of the step).

    K / c2w hold the N frames; a multi-host run pads the per-frame pixel arrays (rgb, depth,
    labels, features) to a multiple of the devices and shards them along frames, so
    sample_batch counts frames by K, never by the pixel arrays.
    """

    rgb: jax.Array  # uint8 [N, H, W, 3]
    depth: jax.Array  # float32 [N, H, W] metres
    K: jax.Array  # float32 [N, 3, 3]
    c2w: jax.Array  # float32 [N, 4, 4]
    center: jax.Array  # float32 [3] SceneNorm.center
    scale: jax.Array  # float32 [] SceneNorm.scale
    semantic: jax.Array | None = None  # uint16 [N, H, W]
    instance: jax.Array | None = None  # uint16 [N, H, W]
    features: jax.Array | None = None  # float16 [N, h, w, D]
    is_thing: jax.Array | None = None  # bool [C + 1]
    depth_pixels: jax.Array | None = None  # int32 [M] flat [N, H, W] indices with depth > 0
    class_weight: jax.Array | None = None  # float32 [C + 1] semantic loss weight per class

    def without_frames(self) -> "DeviceData":
        """Only what a step given a host-gathered batch reads (center, scale, is_thing,
        class_weight)."""
        return self._replace(rgb=None, depth=None, K=None, c2w=None, semantic=None,
                             instance=None, features=None, depth_pixels=None)


def _feature_corners(u: jax.Array, v: jax.Array, h: int, w: int, height: int, width: int):
    """Low-res cells (x0, y0, x1, y1) int32 [R] around full-res pixels (u, v) [R] and the
    bilinear weights (ax, ay) float32 [R, 1]; pixel centres align: full-res u maps to
    (u + 0.5) * w / W - 0.5 in a w-wide map."""
    fx = jnp.clip((u + 0.5) * (w / width) - 0.5, 0.0, w - 1.0)
    fy = jnp.clip((v + 0.5) * (h / height) - 0.5, 0.0, h - 1.0)
    x0 = jnp.minimum(jnp.floor(fx), w - 2.0) if w > 1 else jnp.zeros_like(fx)
    y0 = jnp.minimum(jnp.floor(fy), h - 2.0) if h > 1 else jnp.zeros_like(fy)
    ax, ay = (fx - x0)[:, None], (fy - y0)[:, None]
    x0i, y0i = x0.astype(jnp.int32), y0.astype(jnp.int32)
    return x0i, y0i, jnp.minimum(x0i + 1, w - 1), jnp.minimum(y0i + 1, h - 1), ax, ay


def _blend(f00, f01, f10, f11, ax, ay) -> jax.Array:
    """float32 [R, D] bilinear mix of the corner values [R, D] (row y0 / y1, column x0 / x1)."""
    f = lambda a: a.astype(jnp.float32)
    return ((1 - ay) * ((1 - ax) * f(f00) + ax * f(f01))
            + ay * ((1 - ax) * f(f10) + ax * f(f11)))


def bilinear_features(features: jax.Array, frame: jax.Array, u: jax.Array, v: jax.Array,
                      height: int, width: int) -> jax.Array:
    """float32 [R, D] of low-res maps features [N, h, w, D] at full-res pixel centres (u, v) [R].

    Pixel centres align: full-res u maps to (u + 0.5) * w / W - 0.5 in the low-res map.
    """
    _, h, w, _ = features.shape
    x0i, y0i, x1i, y1i, ax, ay = _feature_corners(u, v, h, w, height, width)
    return _blend(features[frame, y0i, x0i], features[frame, y0i, x1i],
                  features[frame, y1i, x0i], features[frame, y1i, x1i], ax, ay)


def draw_flat(key: jax.Array, batch: int, n: int, height: int, width: int,
              num_depth_pixels: int = 0, depth_rays: int = 0) -> tuple[jax.Array, jax.Array]:
    """(flat int32 [batch - depth_rays] uniform over all n x height x width pixels, pick int32
    [depth_rays] uniform over num_depth_pixels): a batch's draw, for the device (draw_pixels)
    and the host (sample_batch_host) alike. depth_rays 0 draws as before, key for key."""
    if depth_rays <= 0:
        return (jax.random.randint(key, (batch,), 0, n * height * width, dtype=jnp.int32),
                jnp.zeros(0, jnp.int32))
    if num_depth_pixels <= 0:
        raise ValueError("depth_rays > 0 needs pixels with depth (TrainData.depth_pixels)")
    k_all, k_depth = jax.random.split(key)
    return (jax.random.randint(k_all, (batch - depth_rays,), 0, n * height * width,
                               dtype=jnp.int32),
            jax.random.randint(k_depth, (depth_rays,), 0, num_depth_pixels, dtype=jnp.int32))


def _unflatten(flat, height: int, width: int):
    """(frame, v, u) of flat [N, H, W] pixel indices."""
    pix = flat % (height * width)
    return flat // (height * width), pix // width, pix % width


def draw_pixels(key: jax.Array, batch: int, n: int, height: int, width: int,
                depth_pixels: jax.Array | None = None, depth_rays: int = 0):
    """(frame, v, u) int32 [batch]: pixels drawn uniformly (with replacement) over n frames,
    the last depth_rays of them uniformly over depth_pixels (int32 [M] flat indices,
    TrainData.depth_pixels) instead (draw_flat)."""
    m = 0 if depth_pixels is None else int(depth_pixels.shape[0])
    flat, pick = draw_flat(key, batch, n, height, width, m, depth_rays)
    if depth_rays > 0:
        flat = jnp.concatenate([flat, depth_pixels[pick]])
    return _unflatten(flat, height, width)


def _rays_and_targets(K, c2w, center, scale, frame, u, v, rgb, depth, semantic=None,
                      instance=None, feature=None) -> tuple[Rays, dict]:
    """The batch from the rays' pixels and their per-ray K [R, 3, 3], c2w [R, 4, 4] and
    values (rgb uint8 [R, 3], depth [R] m, labels [R], feature float32 [R, D])."""
    uv = jnp.stack([u, v], axis=-1).astype(jnp.float32)
    origin, direction = camera_rays(K, c2w, uv, center, scale)
    targets = {"rgb": rgb.astype(jnp.float32) / 255.0, "depth": depth, "frame": frame}
    if semantic is not None:
        targets["semantic"] = semantic.astype(jnp.int32)
        targets["instance"] = instance.astype(jnp.int32)
    if feature is not None:
        targets["feature"] = feature
    return Rays(origin, direction, depth, scale), targets


def sample_batch(data: DeviceData, key: jax.Array, batch: int,
                 depth_rays: int = 0) -> tuple[Rays, dict]:
    """`batch` rays drawn uniformly (with replacement) over all pixels of all frames, the
    last depth_rays of them over the pixels with depth (data.depth_pixels; draw_pixels).

    Returns (rays, targets): targets rgb [R, 3] in [0, 1], depth [R] metres (0 = none),
    frame int32 [R] (the ray's frame: per-frame instance ids need it), and
    when the data has them semantic / instance int32 [R] and feature [R, D].
    """
    n, (height, width) = data.K.shape[0], data.depth.shape[1:]  # depth may be padded
    frame, v, u = draw_pixels(key, batch, n, height, width, data.depth_pixels, depth_rays)
    feature = None if data.features is None else bilinear_features(
        data.features, frame, u.astype(jnp.float32), v.astype(jnp.float32), height, width)
    labelled = data.semantic is not None
    return _rays_and_targets(
        data.K[frame], data.c2w[frame], data.center, data.scale, frame, u, v,
        data.rgb[frame, v, u], data.depth[frame, v, u],
        data.semantic[frame, v, u] if labelled else None,
        data.instance[frame, v, u] if labelled else None, feature)


_draw_flat_jit = jax.jit(draw_flat, static_argnums=(1, 2, 3, 4, 5, 6))


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5))
def _corners_jit(u, v, h, w, height, width):
    return _feature_corners(u.astype(jnp.float32), v.astype(jnp.float32), h, w, height, width)


def _gather(array: np.ndarray, *corners) -> list[jax.Array]:
    """array[index] for each index tuple in `corners`, as device arrays; a memory-mapped
    array's faulted-in pages are dropped afterwards (streaming.release_pages)."""
    out = [jnp.asarray(np.asarray(array[index])) for index in corners]
    release_pages(array)
    return out


def sample_batch_host(data: "TrainData", norm, key: jax.Array, batch: int,
                      depth_rays: int = 0) -> tuple[Rays, dict]:
    """`sample_batch`'s batch for the same key, read from host arrays (memory-mapped ones
    stay on disk: only the drawn pixels and feature cells are read, and their pages dropped
    after each gather), for frames too many to hold on the device. norm: SceneNorm. Same
    rays and targets as sample_batch."""
    n, height, width = data.depth.shape
    depth_pixels = data.depth_pixels() if depth_rays > 0 else np.zeros(0, np.int32)
    flat, pick = (np.asarray(a) for a in _draw_flat_jit(key, batch, n, height, width,
                                                       len(depth_pixels), depth_rays))
    frame, v, u = _unflatten(np.concatenate([flat, depth_pixels[pick]]), height, width)
    pixel = (frame, v, u)
    feature = None
    if data.features is not None:
        _, h, w, _ = data.features.shape
        x0, y0, x1, y1, ax, ay = _corners_jit(jnp.asarray(u), jnp.asarray(v), h, w, height,
                                              width)
        x0, y0, x1, y1 = (np.asarray(a) for a in (x0, y0, x1, y1))
        cells = _gather(data.features, (frame, y0, x0), (frame, y0, x1), (frame, y1, x0),
                        (frame, y1, x1))
        feature = _blend_jit(*cells, ax, ay)
    labelled = data.semantic is not None
    return _assemble_jit(
        jnp.asarray(data.K[frame], jnp.float32), jnp.asarray(data.c2w[frame], jnp.float32),
        jnp.asarray(norm.center, jnp.float32), jnp.asarray(norm.scale, jnp.float32),
        *(jnp.asarray(a) for a in (frame, u, v)), *_gather(data.rgb, pixel),
        *_gather(data.depth, pixel),
        *(_gather(data.semantic, pixel) if labelled else [None]),
        *(_gather(data.instance, pixel) if labelled else [None]), feature)


_blend_jit = jax.jit(_blend)
_assemble_jit = jax.jit(_rays_and_targets)
