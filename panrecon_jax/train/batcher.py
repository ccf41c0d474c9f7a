"""Training frames kept on device and a ray batcher that samples them inside the jitted step.

`TrainData` holds host arrays of the training frames (built from a Scene, plus stage 2's
labels and features); `to_device` turns it into `DeviceData`, a pytree of compact device
arrays (uint8 rgb, float32 depth, uint16 labels, float16 features). `sample_batch` draws the
configured number of rays uniformly over all pixels of all frames with a jax key, so no
host transfer happens per step and every batch has the same shape.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.field.rays import Rays, camera_rays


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

    def __post_init__(self):
        self.rgb = np.asarray(self.rgb)
        self.depth = np.asarray(self.depth, np.float32)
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
        self.depth = np.where(np.isfinite(self.depth) & (self.depth > 0), self.depth, 0.0
                              ).astype(np.float32)
        for name in ("semantic", "instance"):
            arr = getattr(self, name)
            if arr is not None:
                arr = np.asarray(arr)
                if arr.shape != self.depth.shape:
                    raise ValueError(f"TrainData.{name} must be [N, H, W] = {self.depth.shape}, "
                                     f"got {arr.shape}")
                setattr(self, name, arr.astype(np.uint16))
        if self.features is not None:
            f = np.asarray(self.features)
            if f.ndim != 4 or f.shape[0] != n:
                raise ValueError(f"TrainData.features must be [N, h, w, D] with N = {n}, "
                                 f"got {f.shape}")
            self.features = f.astype(np.float16)

    @classmethod
    def from_scene(cls, scene, indices=None) -> "TrainData":
        """The frames `indices` (default: all) of a Scene, read into memory."""
        idx = np.arange(scene.num_frames) if indices is None else np.asarray(indices, np.int64)
        return cls(rgb=np.asarray(scene.rgb[idx]), depth=np.asarray(scene.depth[idx], np.float32),
                   K=scene.K[idx], c2w=scene.c2w[idx], names=[scene.names[i] for i in idx])

    def with_labels(self, semantic: np.ndarray, instance: np.ndarray,
                    features: np.ndarray | None = None) -> "TrainData":
        """A copy carrying stage 2's corrected semantic / global instance maps and features."""
        return dataclasses.replace(self, semantic=semantic, instance=instance, features=features)

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def has_labels(self) -> bool:
        return self.semantic is not None and self.instance is not None

    def to_device(self, norm, *, thing_mask: np.ndarray | None = None,
                  num_instances: int | None = None) -> "DeviceData":
        """Device arrays for the step; thing_mask bool [C + 1] (ClassRegistry.thing_mask()).

        num_instances: instance slots incl. 0; ids at or above it are an error here rather
        than a silent wrong target later.
        """
        return jax.tree.map(jnp.asarray, self.host_arrays(norm, thing_mask=thing_mask,
                                                          num_instances=num_instances))

    def host_arrays(self, norm, *, thing_mask: np.ndarray | None = None,
                    num_instances: int | None = None) -> "DeviceData":
        """The checked DeviceData as host numpy arrays (to_device's arguments), so a multi-host
        run can place each process's share of the frames itself (train/distributed.py)."""
        if self.has_labels:
            if thing_mask is None:
                raise ValueError("TrainData.to_device: labels need the registry's thing_mask")
            thing_mask = np.asarray(thing_mask, bool)
            top = int(self.semantic.max(initial=0))
            if top >= thing_mask.shape[0]:
                raise ValueError(f"TrainData.semantic has class id {top} but the registry has "
                                 f"only {thing_mask.shape[0] - 1} classes")
            if num_instances is not None and int(self.instance.max(initial=0)) >= num_instances:
                raise ValueError(f"TrainData.instance has id {int(self.instance.max())} but the "
                                 f"field has {num_instances} instance slots (ids 0.."
                                 f"{num_instances - 1}); raise config.field.max_instances")
        return DeviceData(
            rgb=self.rgb, depth=self.depth,
            K=np.asarray(self.K, np.float32), c2w=np.asarray(self.c2w, np.float32),
            center=np.asarray(norm.center, np.float32),
            scale=np.asarray(norm.scale, np.float32),
            semantic=self.semantic, instance=self.instance, features=self.features,
            is_thing=None if thing_mask is None else np.asarray(thing_mask))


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


def bilinear_features(features: jax.Array, frame: jax.Array, u: jax.Array, v: jax.Array,
                      height: int, width: int) -> jax.Array:
    """float32 [R, D] of low-res maps features [N, h, w, D] at full-res pixel centres (u, v) [R].

    Pixel centres align: full-res u maps to (u + 0.5) * w / W - 0.5 in the low-res map.
    """
    _, h, w, _ = features.shape
    fx = jnp.clip((u + 0.5) * (w / width) - 0.5, 0.0, w - 1.0)
    fy = jnp.clip((v + 0.5) * (h / height) - 0.5, 0.0, h - 1.0)
    x0 = jnp.minimum(jnp.floor(fx), w - 2.0) if w > 1 else jnp.zeros_like(fx)
    y0 = jnp.minimum(jnp.floor(fy), h - 2.0) if h > 1 else jnp.zeros_like(fy)
    ax, ay = (fx - x0)[:, None], (fy - y0)[:, None]
    x0i, y0i = x0.astype(jnp.int32), y0.astype(jnp.int32)
    x1i, y1i = jnp.minimum(x0i + 1, w - 1), jnp.minimum(y0i + 1, h - 1)
    f = lambda yy, xx: features[frame, yy, xx].astype(jnp.float32)
    return ((1 - ay) * ((1 - ax) * f(y0i, x0i) + ax * f(y0i, x1i))
            + ay * ((1 - ax) * f(y1i, x0i) + ax * f(y1i, x1i)))


def sample_batch(data: DeviceData, key: jax.Array, batch: int) -> tuple[Rays, dict]:
    """`batch` rays drawn uniformly (with replacement) over all pixels of all frames.

    Returns (rays, targets): targets rgb [R, 3] in [0, 1], depth [R] metres (0 = none),
    frame int32 [R] (the ray's frame: per-frame instance ids need it), and
    when the data has them semantic / instance int32 [R] and feature [R, D].
    """
    n, (height, width) = data.K.shape[0], data.depth.shape[1:]  # depth may be padded
    flat = jax.random.randint(key, (batch,), 0, n * height * width, dtype=jnp.int32)
    frame = flat // (height * width)
    pix = flat % (height * width)
    v, u = pix // width, pix % width
    uv = jnp.stack([u, v], axis=-1).astype(jnp.float32)
    origin, direction = camera_rays(data.K[frame], data.c2w[frame], uv, data.center, data.scale)
    depth = data.depth[frame, v, u]
    targets = {"rgb": data.rgb[frame, v, u].astype(jnp.float32) / 255.0, "depth": depth,
               "frame": frame}
    if data.semantic is not None:
        targets["semantic"] = data.semantic[frame, v, u].astype(jnp.int32)
        targets["instance"] = data.instance[frame, v, u].astype(jnp.int32)
    if data.features is not None:
        targets["feature"] = bilinear_features(data.features, frame, u.astype(jnp.float32),
                                               v.astype(jnp.float32), height, width)
    return Rays(origin, direction, depth, data.scale), targets
