"""Sample placement along rays: a depth band, uniform samples and NeuS importance up-sampling.

Axis conventions: `t` float32 [R, S] ray parameters (z-depth in metres, see rays.py), sorted
along the last axis; `w` float32 [R, S] rendering weights aligned with `t`. Shapes are fixed:
every ray gets the same number of samples whether or not it has a depth measurement (rays
without depth put their band samples uniformly over [near, far] instead).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from panrecon_jax.field.rays import Rays, box_exit


@dataclasses.dataclass(frozen=True)
class SamplingSpec:
    """config.field.sampling as a hashable value."""

    n_band: int  # samples in [d - band_m, d + band_m]
    band_m: float
    n_uniform: int  # samples over [near, far]
    n_importance: int  # NeuS up-samples from the coarse weights
    near_m: float
    far_m: float  # 0 = where the ray leaves the [-1, 1]^3 box

    def __post_init__(self):
        if self.n_band < 0 or self.n_uniform < 0 or self.n_importance < 0:
            raise ValueError(f"field.sampling sample counts must be >= 0, got {self}")
        if self.n_band + self.n_uniform < 2:
            raise ValueError(f"field.sampling needs n_band + n_uniform >= 2, got {self}")
        if self.near_m < 0 or self.far_m < 0 or self.band_m <= 0:
            raise ValueError(f"field.sampling needs near_m, far_m >= 0 and band_m > 0, got {self}")

    @classmethod
    def from_config(cls, cfg) -> "SamplingSpec":
        return cls(int(cfg.n_band), float(cfg.band_m), int(cfg.n_uniform),
                   int(cfg.n_importance), float(cfg.near_m), float(cfg.far_m))

    @property
    def n_coarse(self) -> int:
        return self.n_band + self.n_uniform

    @property
    def n_total(self) -> int:
        return self.n_coarse + self.n_importance


def near_far(rays: Rays, spec: SamplingSpec) -> tuple[jax.Array, jax.Array]:
    """float32 [R] near and far z-depths in metres (far = box exit when far_m = 0)."""
    near = jnp.full(rays.depth.shape, spec.near_m, jnp.float32)
    far = box_exit(rays.origin, rays.direction) if spec.far_m <= 0 else \
        jnp.full(rays.depth.shape, spec.far_m, jnp.float32)
    return near, jnp.maximum(far, near + 1e-3)


def _strata(key: jax.Array | None, shape: tuple[int, int]) -> jax.Array:
    """float32 [R, n] positions in [0, 1]: stratum centres, jittered within strata if key."""
    n = shape[1]
    u = jnp.full(shape, 0.5, jnp.float32) if key is None else jax.random.uniform(key, shape)
    return (jnp.arange(n, dtype=jnp.float32)[None, :] + u) / n


def coarse_samples(rays: Rays, key: jax.Array | None, spec: SamplingSpec) -> jax.Array:
    """float32 [R, n_band + n_uniform] sorted z-depths; key None = deterministic (evaluation)."""
    near, far = near_far(rays, spec)
    r = rays.depth.shape[0]
    k1, k2 = (None, None) if key is None else jax.random.split(key)
    t_uni = near[:, None] + (far - near)[:, None] * _strata(k1, (r, spec.n_uniform))
    parts = [t_uni]
    if spec.n_band:
        s = _strata(k2, (r, spec.n_band))
        d = rays.depth[:, None]
        band = jnp.clip(d + spec.band_m * (2.0 * s - 1.0), near[:, None], far[:, None])
        extra = near[:, None] + (far - near)[:, None] * s  # rays without depth: more uniform
        parts.append(jnp.where(d > 0, band, extra))
    return jnp.sort(jnp.concatenate(parts, axis=-1), axis=-1)


def importance_samples(t: jax.Array, w: jax.Array, n: int, key: jax.Array | None) -> jax.Array:
    """float32 [R, n] sorted z-depths drawn from the piecewise-constant pdf of w on [t_i, t_i+1].

    t, w float32 [R, S]; the weight of sample i is spread over the interval to the next
    sample (the last weight is dropped). Inverse CDF, no gradient (NeuS up-sampling).
    """
    t, w = jax.lax.stop_gradient(t), jax.lax.stop_gradient(w)
    w = w[:, :-1] + 1e-5  # [R, S - 1]; a floor keeps the pdf proper on empty rays
    cdf = jnp.cumsum(w, axis=-1) / jnp.sum(w, axis=-1, keepdims=True)
    cdf = jnp.concatenate([jnp.zeros_like(cdf[:, :1]), cdf], axis=-1)  # [R, S]
    cdf = cdf.at[:, -1].set(1.0)
    u = _strata(key, (t.shape[0], n))  # [R, n]
    # index of the interval holding u: count of cdf knots <= u, minus 1, in [0, S - 2]
    i = jnp.sum((cdf[:, None, :] <= u[:, :, None]).astype(jnp.int32), axis=-1) - 1
    i = jnp.clip(i, 0, t.shape[1] - 2)
    c0 = jnp.take_along_axis(cdf, i, axis=-1)
    c1 = jnp.take_along_axis(cdf, i + 1, axis=-1)
    t0 = jnp.take_along_axis(t, i, axis=-1)
    t1 = jnp.take_along_axis(t, i + 1, axis=-1)
    frac = jnp.clip((u - c0) / jnp.maximum(c1 - c0, 1e-12), 0.0, 1.0)
    return jnp.sort(t0 + frac * (t1 - t0), axis=-1)
