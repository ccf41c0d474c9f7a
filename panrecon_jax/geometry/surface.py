"""Ray-surface intersection of an SDF: sphere tracing to a bracket, then regula falsi.

Axis convention: rays along the leading axis; `origins`, `dirs` float [R, 3] in the SDF's
coordinates (normalised, docs/conventions.md); `t` is the ray parameter, x = o + t d, so with
unnormalised z = 1 camera directions t is z-depth. The march takes a fixed number of steps
of max(step_scale |sdf| / |d|, min_step) and keeps the first sign change; the Illinois
variant of regula falsi then refines t inside that bracket, all rays at once. Near a
surface the SDF is almost linear across a bracket, so it converges in 2-4 SDF queries a
ray where bisection takes 8-11 (docs/method.md, "Sphere tracing: regula falsi"). Jittable
and vectorised over rays; `sdf_fn(x: [M, 3]) -> [M]` is called on all rays at once.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

SdfFn = Callable[[jax.Array], jax.Array]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SurfaceHits:
    """First surface crossing of each ray."""

    t: jax.Array  # float32 [R], ray parameter of the hit (far where no hit)
    hit: jax.Array  # bool [R], the ray crossed the zero level within [near, far]
    points: jax.Array  # float32 [R, 3], o + t d


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MarchState:
    """Per-ray sphere-tracing state, float32 / bool [R]; a ray freezes once it has a bracket."""

    t: jax.Array  # current ray parameter
    s: jax.Array  # SDF at t
    lo: jax.Array  # bracket [lo, hi] around the first sign change (valid where found)
    hi: jax.Array
    s_lo: jax.Array  # SDF at lo and hi (where found: opposite signs, or one of them 0)
    s_hi: jax.Array
    found: jax.Array

    def done(self, far: jax.Array) -> jax.Array:
        """bool [R]: the ray needs no more march steps (bracketed, or at far)."""
        return self.found | (self.t >= far)


def _sdf_along(sdf_fn: SdfFn, origins, dirs, t):
    return jnp.reshape(sdf_fn(origins + t[:, None] * dirs), t.shape)


def march_init(sdf_fn: SdfFn, origins: jax.Array, dirs: jax.Array,
               near: jax.Array) -> MarchState:
    """The state of rays origins, dirs float [R, 3] at t = near float [R]."""
    s0 = _sdf_along(sdf_fn, origins, dirs, near)
    return MarchState(t=near, s=s0, lo=near, hi=near, s_lo=s0, s_hi=s0, found=s0 == 0)


def march(sdf_fn: SdfFn, origins: jax.Array, dirs: jax.Array, state: MarchState,
          far: jax.Array, min_step: jax.Array, *, n_steps: int,
          step_scale: float = 1.0) -> MarchState:
    """n_steps sphere-tracing steps of max(step_scale |sdf| / |d|, min_step), resumable.

    Running k steps and then m more equals running k + m steps, so a caller may drop the
    rays that are done between calls (views.py does, to skip converged rays).
    """
    inv_len = 1.0 / jnp.linalg.norm(dirs, axis=-1)

    def body(st: MarchState, _):
        step = jnp.maximum(step_scale * jnp.abs(st.s) * inv_len, min_step)
        t_new = jnp.minimum(st.t + step, far)
        s_new = _sdf_along(sdf_fn, origins, dirs, t_new)
        cross = ~st.found & (st.t < far) & (jnp.sign(s_new) != jnp.sign(st.s))
        found = st.found | cross
        return MarchState(t=jnp.where(found, st.t, t_new), s=jnp.where(found, st.s, s_new),
                          lo=jnp.where(cross, st.t, st.lo), hi=jnp.where(cross, t_new, st.hi),
                          s_lo=jnp.where(cross, st.s, st.s_lo),
                          s_hi=jnp.where(cross, s_new, st.s_hi), found=found), None

    state, _ = jax.lax.scan(body, state, None, length=n_steps)
    return state


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Bracket:
    """Per-ray regula-falsi state, float32 / bool [R]: the root lies in [a, b] (any order)."""

    a: jax.Array
    fa: jax.Array  # SDF at a (Illinois: halved each time a is kept)
    b: jax.Array  # the latest estimate's end
    fb: jax.Array
    t: jax.Array  # the latest estimate
    done: jax.Array  # converged, exact, or never bracketed


def bracket_of(state: MarchState, far: jax.Array) -> Bracket:
    """The march's brackets as regula-falsi state; rays without one are done (miss at far)."""
    found = state.found
    a, b = jnp.where(found, state.lo, far), jnp.where(found, state.hi, far)
    fa, fb = state.s_lo, state.s_hi
    exact = found & ((fa == 0) | (fb == 0))
    t0 = jnp.where(fa == 0, a, b)  # exact zeros, and the start of every other ray
    return Bracket(a=a, fa=fa, b=b, fb=fb, t=t0, done=~found | exact)


def regula_falsi(sdf_fn: SdfFn, origins: jax.Array, dirs: jax.Array, br: Bracket, *,
                 tol: float, max_iter: int) -> Bracket:
    """Up to max_iter Illinois regula-falsi iterations on the rays not done, resumable.

    Stops early once every ray is done. Each ray's iterations depend on its own state only,
    so k iterations and then m more equal k + m, and a caller may drop the done rays between
    calls (views.py does: most rays converge in 2-4, a chunk's slowest may take 11).
    """
    def estimate(a, fa, b, fb):
        denom = fb - fa
        c = (a * fb - b * fa) / jnp.where(denom != 0, denom, 1.0)
        c = jnp.where((denom != 0) & jnp.isfinite(c), c, 0.5 * (a + b))
        return jnp.clip(c, jnp.minimum(a, b), jnp.maximum(a, b))

    def cond(carry):
        i, br = carry
        return (i < max_iter) & ~jnp.all(br.done)

    def body(carry):
        i, br = carry
        c = estimate(br.a, br.fa, br.b, br.fb)
        fc = _sdf_along(sdf_fn, origins, dirs, c)
        flip = jnp.sign(fc) != jnp.sign(br.fb)  # the root lies between b and c: a takes b
        a_new = jnp.where(flip, br.b, br.a)
        fa_new = jnp.where(flip, br.fb, 0.5 * br.fa)  # Illinois: halve a kept end's value
        now = ((jnp.abs(c - br.t) < tol) & (jnp.abs(fc) < tol)) | (fc == 0) | \
            (jnp.abs(c - a_new) < tol)  # the new bracket [a_new, c] is narrower than tol
        keep = lambda new, old: jnp.where(br.done, old, new)  # noqa: E731
        return i + 1, Bracket(a=keep(a_new, br.a), fa=keep(fa_new, br.fa), b=keep(c, br.b),
                              fb=keep(fc, br.fb), t=keep(c, br.t), done=br.done | now)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), br))[1]


def refine(sdf_fn: SdfFn, origins: jax.Array, dirs: jax.Array, state: MarchState,
           far: jax.Array, *, tol: float = 1e-5, max_iter: int = 40) -> SurfaceHits:
    """Each bracketed ray's zero by Illinois regula falsi; unbracketed rays miss at far.

    A ray is done once its bracket is narrower than tol (t units), or its last step moved t
    by less than tol and |sdf| there is below tol (SDF units), or its SDF is exactly 0; the
    loop ends when every ray is done or after max_iter SDF queries. Every estimate stays
    inside the ray's bracket (the midpoint where the secant is not finite, e.g. a NaN SDF).
    A lax.while_loop: t is not reverse-differentiable (no caller differentiates it).
    """
    br = regula_falsi(sdf_fn, origins, dirs, bracket_of(state, far), tol=tol,
                      max_iter=max_iter)
    t = jnp.where(state.found, br.t, far)
    return SurfaceHits(t=t, hit=state.found, points=origins + t[:, None] * dirs)


def default_min_step(near, far, n_steps: int):
    """The smallest march step that still reaches far within n_steps."""
    return (far - near) / n_steps


def trace_surface(sdf_fn: SdfFn, origins: jax.Array, dirs: jax.Array, *, near, far,
                  n_steps: int = 64, min_step: float | None = None, step_scale: float = 1.0,
                  tol: float = 1e-5, max_iter: int = 40) -> SurfaceHits:
    """First zero of the SDF along each ray in [near, far] (scalars or float [R]).

    origins, dirs: float [R, 3]; min_step: smallest march step in t units (default
    (far - near) / n_steps, so the march always reaches far); tol: refine's tolerance in t
    units and SDF units, max_iter its most SDF queries a ray. Surfaces thinner than min_step can be stepped over.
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
        min_step = default_min_step(near, far, n_steps)
    min_step = jnp.broadcast_to(jnp.asarray(min_step, jnp.float32), (r,))
    state = march(sdf_fn, origins, dirs, march_init(sdf_fn, origins, dirs, near), far, min_step,
                  n_steps=n_steps, step_scale=step_scale)
    return refine(sdf_fn, origins, dirs, state, far, tol=tol, max_iter=max_iter)
