"""Ray-surface intersection of an SDF: sphere tracing to a bracket, then an optimistix root.

Axis convention: rays along the leading axis; `origins`, `dirs` float [R, 3] in the SDF's
coordinates (normalised, DESIGN section 3); `t` is the ray parameter, x = o + t d, so with
unnormalised z = 1 camera directions t is z-depth. The march takes a fixed number of steps
of max(step_scale |sdf| / |d|, min_step) and keeps the first sign change; bisection
(optimistix.root_find) then refines t inside that bracket. Everything is jittable and
vectorised over rays; `sdf_fn(x: [M, 3]) -> [M]` is called on all rays at once while
marching and per ray (under vmap) while bisecting.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import optimistix as optx

SdfFn = Callable[[jax.Array], jax.Array]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SurfaceHits:
    """First surface crossing of each ray."""

    t: jax.Array  # float32 [R], ray parameter of the hit (far where no hit)
    hit: jax.Array  # bool [R], the ray crossed the zero level within [near, far]
    points: jax.Array  # float32 [R, 3], o + t d


def _bracket(sdf_fn: SdfFn, origins, dirs, near, far, *, n_steps, min_step, step_scale):
    """Sphere-trace every ray; (lo, hi, s_lo, found) around the first sign change."""
    inv_len = 1.0 / jnp.linalg.norm(dirs, axis=-1)

    def at(t):
        return jnp.reshape(sdf_fn(origins + t[:, None] * dirs), t.shape)

    def body(carry, _):
        t, s, lo, hi, s_lo, found = carry
        step = jnp.maximum(step_scale * jnp.abs(s) * inv_len, min_step)
        t_new = jnp.minimum(t + step, far)
        s_new = at(t_new)
        cross = ~found & (t < far) & (jnp.sign(s_new) != jnp.sign(s))
        lo = jnp.where(cross, t, lo)
        hi = jnp.where(cross, t_new, hi)
        s_lo = jnp.where(cross, s, s_lo)
        found = found | cross
        t = jnp.where(found, t, t_new)
        s = jnp.where(found, s, s_new)
        return (t, s, lo, hi, s_lo, found), None

    s0 = at(near)
    on_surface = s0 == 0
    init = (near, s0, near, near, jnp.ones_like(s0), on_surface)
    (_, _, lo, hi, s_lo, found), _ = jax.lax.scan(body, init, None, length=n_steps)
    return lo, hi, s_lo, found


def trace_surface(sdf_fn: SdfFn, origins: jax.Array, dirs: jax.Array, *, near, far,
                  n_steps: int = 64, min_step: float | None = None, step_scale: float = 1.0,
                  tol: float = 1e-5, max_bisect: int = 40) -> SurfaceHits:
    """First zero of the SDF along each ray in [near, far] (scalars or float [R]).

    origins, dirs: float [R, 3]; min_step: smallest march step in t units (default
    (far - near) / n_steps, so the march always reaches far); tol: bisection tolerance in t
    units and SDF units. Surfaces thinner than min_step can be stepped over.
    """
    origins = jnp.asarray(origins, jnp.float32)
    dirs = jnp.asarray(dirs, jnp.float32)
    if origins.ndim != 2 or origins.shape[-1] != 3 or dirs.shape != origins.shape:
        raise ValueError(f"origins and dirs must both be [R, 3], got {origins.shape} and "
                         f"{dirs.shape}")
    r = origins.shape[0]
    near = jnp.broadcast_to(jnp.asarray(near, jnp.float32), (r,))
    far = jnp.broadcast_to(jnp.asarray(far, jnp.float32), (r,))
    if min_step is None:
        min_step = (far - near) / n_steps
    min_step = jnp.broadcast_to(jnp.asarray(min_step, jnp.float32), (r,))
    lo, hi, s_lo, found = _bracket(sdf_fn, origins, dirs, near, far, n_steps=n_steps,
                                   min_step=min_step, step_scale=step_scale)
    # missed rays get the empty bracket [far, far] with the linear residual t - far,
    # so bisection stops on them at once
    lo = jnp.where(found, lo, far)
    hi = jnp.where(found, hi, far)
    side = -jnp.sign(jnp.where(s_lo == 0, 1.0, s_lo))  # makes g(lo) <= 0 <= g(hi)

    def residual(t, args):
        o, d, sgn, ok, anchor = args
        g = sgn * jnp.reshape(sdf_fn((o + t * d)[None, :]), ())
        return jnp.where(ok, g, t - anchor)

    solver = optx.Bisection(rtol=0.0, atol=tol, flip=False)

    def solve(o, d, sgn, ok, a, b):
        sol = optx.root_find(residual, solver, 0.5 * (a + b), args=(o, d, sgn, ok, b),
                             options=dict(lower=a, upper=b), max_steps=max_bisect,
                             throw=False)
        return sol.value

    t = jax.vmap(solve)(origins, dirs, side, found, lo, hi)
    t = jnp.where(found, jnp.clip(t, lo, hi), far)
    return SurfaceHits(t=t, hit=found, points=origins + t[:, None] * dirs)
