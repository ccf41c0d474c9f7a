"""Rays in the field's normalised frame, parameterised by camera z-depth in metres.

Conventions (panrecon_jax/data/camera.py): OpenCV camera axes, integer pixel coordinates are
pixel centres, depth is z-depth. A ray is x_n(t) = origin + t * direction with
origin = (camera centre - center) / scale and direction = R [x, y, 1]_cam / scale, so the ray
parameter `t` is the z-depth of the point in metres and a sample at t = D(x) lies on the
observed surface. The metric length of the ray per unit t is |direction| * scale.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.data import camera

HIGHEST = jax.lax.Precision.HIGHEST  # camera math must not drop to bf16 passes on accelerators


class Rays(NamedTuple):
    """A batch of R rays (a pytree, so it passes through jit)."""

    origin: jax.Array  # float32 [R, 3], normalised units
    direction: jax.Array  # float32 [R, 3], normalised units per metre of z-depth
    depth: jax.Array  # float32 [R], observed z-depth in metres, 0 = none
    scale: jax.Array  # float32 [], metres per normalised unit (SceneNorm.scale)

    @property
    def num(self) -> int:
        return int(self.origin.shape[0])


def camera_rays(K: jax.Array, c2w: jax.Array, uv: jax.Array, center: jax.Array,
                scale: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(origin, direction) float32 [R, 3] of pixels uv [R, 2] for per-ray K [R, 3, 3], c2w [R, 4, 4].

    Same formula as camera.camera_dirs (skew included), in jnp so it runs inside the step.
    """
    fx, fy, skew = K[:, 0, 0], K[:, 1, 1], K[:, 0, 1]
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    y = (uv[:, 1] - cy) / fy
    x = (uv[:, 0] - cx - skew * y) / fx
    d_cam = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)  # [R, 3], z = 1
    d_world = jnp.einsum("rij,rj->ri", c2w[:, :3, :3], d_cam, precision=HIGHEST)
    origin = (c2w[:, :3, 3] - center[None, :]) / scale
    return origin, d_world / scale


def image_rays(K: np.ndarray, c2w: np.ndarray, height: int, width: int, center: np.ndarray,
               scale: float) -> Rays:
    """Rays of every pixel of one image, row-major [H * W] (NumPy on the host, no depth)."""
    uv = camera.pixel_grid(height, width).reshape(-1, 2)
    d_cam = camera.camera_dirs(np.asarray(K, np.float64), uv)
    c2w = np.asarray(c2w, np.float64)
    d_world = d_cam @ c2w[:3, :3].T / scale
    origin = np.broadcast_to((c2w[:3, 3] - np.asarray(center, np.float64)) / scale, d_world.shape)
    return Rays(jnp.asarray(origin, jnp.float32), jnp.asarray(d_world, jnp.float32),
                jnp.zeros((uv.shape[0],), jnp.float32), jnp.asarray(scale, jnp.float32))


def box_exit(origin: jax.Array, direction: jax.Array) -> jax.Array:
    """float32 [R] ray parameter where the ray leaves [-1, 1]^3 (slab method; 0 if it misses)."""
    safe = jnp.where(jnp.abs(direction) < 1e-9, jnp.where(direction < 0, -1e-9, 1e-9), direction)
    t1 = (-1.0 - origin) / safe
    t2 = (1.0 - origin) / safe
    t_far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    return jnp.maximum(t_far, 0.0)


def metres_per_t(rays: Rays) -> jax.Array:
    """float32 [R] metric ray length per unit of the z-depth parameter t."""
    return jnp.linalg.norm(rays.direction, axis=-1) * rays.scale
