"""JAX camera math for jitted stages, with the conventions of panrecon_jax/data/camera.py.

OpenCV axes (x right, y down, z forward); `c2w` float [4, 4] camera to world; `K` [3, 3];
pixel (u, v) = (column, row), integer coordinates are pixel centres; depth is z-depth.
Matmuls use Precision.HIGHEST (the CPU/GPU default may drop to bfloat16 passes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_HI = jax.lax.Precision.HIGHEST


def camera_dirs(K: jax.Array, uv: jax.Array) -> jax.Array:
    """Camera-frame directions float [..., 3] with z = 1 through pixels uv [..., 2]."""
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def pixel_rays(K: jax.Array, c2w: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World ray origins and z = 1 directions [N, 3] through pixels uv [N, 2].

    With these directions the ray parameter t is z-depth in the world's units.
    """
    d_cam = camera_dirs(K, uv)
    dirs = jnp.matmul(d_cam, c2w[:3, :3].T, precision=_HI)
    origins = jnp.broadcast_to(c2w[:3, 3], dirs.shape)
    return origins, dirs


def project(points: jax.Array, K: jax.Array, c2w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Pixels float [N, 2] and z-depths float [N] of world points [N, 3] (z <= 0: behind)."""
    pc = jnp.matmul(points - c2w[None, :3, 3], c2w[:3, :3], precision=_HI)
    z = pc[:, 2]
    zs = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    uvw = jnp.matmul(pc, K.T, precision=_HI)
    return uvw[:, :2] / zs[:, None], z


def depth_test(points: jax.Array, K: jax.Array, c2w: jax.Array, depth: jax.Array, *,
               tol: float) -> jax.Array:
    """bool [N]: inside the image, in front, and z within `tol` of depth [H, W] (0 = none)."""
    h, w = depth.shape
    uv, z = project(points, K, c2w)
    u = jnp.floor(uv[:, 0] + 0.5).astype(jnp.int32)
    v = jnp.floor(uv[:, 1] + 0.5).astype(jnp.int32)
    inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = depth[jnp.clip(v, 0, h - 1), jnp.clip(u, 0, w - 1)]
    return inside & (d > 0) & (jnp.abs(z - d) <= tol)
