"""Labelled views of a trained field: per-vertex labels and colours, label images, renders.

Where the panoptic field meets its outputs: the export mesh gets a class, an instance and a
colour per vertex from the heads queried at the vertex; test views are volume-rendered (as in
training) for evaluation; novel views are sphere-traced (regula-falsi-refined) for export.
Instance ids are the argmax over instance slots (slot 0 = none); pixels or vertices whose
class is stuff (or unknown) get instance 0, so panoptic = semantic * 1000 + instance holds.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from panrecon_jax.data import camera
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.field import model
from panrecon_jax.field.model import FieldSpec
from panrecon_jax.field.rays import box_exit
from panrecon_jax.geometry.grid import GridSpec, evaluate_grid
from panrecon_jax.geometry.surface import (SurfaceHits, bracket_of, default_min_step, march,
                                           march_init, regula_falsi)


def panoptic_from_probs(semantic: np.ndarray, instance: np.ndarray | None,
                        thing_mask: np.ndarray, *,
                        instance_class: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(semantic id int32 [...], instance id int32 [...]) from class / slot scores [..., C+1] / [..., I].

    instance_class: int [N + 1], the class of every global id (the association's vote; index
    0 = none). With it the output is panoptically consistent: the class head decides the
    class, and a thing pixel takes the best real instance slot (never 'none') among the
    instances of that class, so an instance never splits into segments of several classes;
    where no instance has the pixel's class, the best slot and its class win. Without it,
    class and slot are independent argmaxes.
    """
    sem = np.argmax(semantic, axis=-1).astype(np.int32)
    if instance is None:
        return sem, np.zeros_like(sem)
    thing = np.asarray(thing_mask, bool)
    if instance_class is None:
        ins = np.argmax(instance, axis=-1).astype(np.int32)
        return sem, np.where(thing[sem], ins, 0).astype(np.int32)
    n_real = min(instance.shape[-1], len(instance_class)) - 1  # slots that are global ids
    if n_real < 1:
        return sem, np.zeros_like(sem)
    slot_class = np.asarray(instance_class, np.int64)[1:n_real + 1]  # [n_real]
    logits = np.asarray(instance)[..., 1:n_real + 1]
    same = slot_class == sem[..., None]  # [..., n_real]: slots of the pixel's class
    has_same = same.any(axis=-1)
    best_same = np.argmax(np.where(same, logits, -np.inf), axis=-1) + 1
    best_any = np.argmax(logits, axis=-1) + 1
    ins = np.where(has_same, best_same, best_any)
    sem = np.where(thing[sem] & ~has_same, slot_class[best_any - 1], sem)
    ins = np.where(thing[sem], ins, 0)
    return sem.astype(np.int32), ins.astype(np.int32)


def drop_small_segments(semantic: np.ndarray, instance: np.ndarray, thing_mask: np.ndarray,
                        min_share: float) -> tuple[np.ndarray, np.ndarray]:
    """One view's labels int [H, W] without the segments covering < min_share of its pixels.

    A segment is a (class, instance) pair, a stuff class's whole region; those below the
    share become unlabelled (0, 0), the small-segment removal of 2D panoptic post-processing:
    speckles of a class or an instance slot the field leaves here and there are not
    objects. Idempotent; min_share <= 0 returns the labels unchanged.
    """
    sem, ins = np.asarray(semantic), np.asarray(instance)
    if min_share <= 0 or sem.size == 0:
        return sem, ins
    thing = np.asarray(thing_mask, bool)
    key = sem.astype(np.int64) << 32 | np.where(thing[sem], ins, 0).astype(np.int64)
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    small = (count < min_share * sem.size)[inverse.reshape(sem.shape)] & (sem > 0)
    return np.where(small, 0, sem).astype(sem.dtype), np.where(small, 0, ins).astype(ins.dtype)


@functools.lru_cache(maxsize=8)
def _point_heads(spec: FieldSpec, labels: bool):
    """Jitted heads at points; one function for renders and mesh vertices (zero dirs_n)."""
    keys = ("rgb", "grad") + (("semantic_logits", "instance_logits") if labels else ())

    def run(params, x_n, dirs_n):
        q = model.query(params, x_n, dirs_n, spec, labels=labels)
        return {k: q[k] for k in keys}

    return jax.jit(run)


def query_points(params: dict, points: np.ndarray, norm: SceneNorm, field_cfg, *,
                 view_dirs: np.ndarray | None = None, labels: bool = True,
                 chunk: int = 32768) -> dict[str, np.ndarray]:
    """Heads at world points float [P, 3] m, in fixed chunks: rgb [P, 3], grad, logits.

    view_dirs: world directions [P, 3] the points are seen along (default: against the SDF
    gradient, i.e. looking at the surface from outside).
    """
    spec = FieldSpec.from_config(field_cfg)
    fn = _point_heads(spec, bool(labels))
    x_n = norm.to_normalized(np.asarray(points, np.float64).reshape(-1, 3)).astype(np.float32)
    dirs = np.zeros_like(x_n) if view_dirs is None else \
        np.asarray(view_dirs, np.float32).reshape(-1, 3)  # zero: against the SDF gradient
    if not len(x_n):  # one dummy point gives the keys and trailing shapes
        one = jax.device_get(fn(params, jnp.zeros((1, 3)), jnp.ones((1, 3))))
        return {k: v[:0] for k, v in one.items()}
    return _in_chunks(lambda x, d: fn(params, x, d), np.arange(len(x_n)), chunk, x_n, dirs)


def vertex_labels(params: dict, vertices: np.ndarray, norm: SceneNorm, field_cfg,
                  thing_mask: np.ndarray, *, chunk: int = 32768,
                  instance_class: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-vertex 'semantic', 'instance' int32 [V] and 'rgb' uint8 [V, 3] of a labelled field."""
    q = query_points(params, vertices, norm, field_cfg, labels=True, chunk=chunk)
    sem, ins = panoptic_from_probs(q["semantic_logits"], q["instance_logits"], thing_mask,
                                   instance_class=instance_class)
    rgb = np.clip(np.round(q["rgb"] * 255), 0, 255).astype(np.uint8)
    return {"semantic": sem, "instance": ins, "rgb": rgb}


def label_images(params: dict, K: np.ndarray, c2w: np.ndarray, height: int, width: int,
                 norm: SceneNorm, field_cfg, thing_mask: np.ndarray, *,
                 chunk: int = 4096, instance_class: np.ndarray | None = None,
                 min_segment_share: float = 0.0) -> dict[str, np.ndarray]:
    """Volume-rendered view (as trained): rgb [H, W, 3], depth [H, W] m, semantic, instance
    (segments below min_segment_share of the view unlabelled: drop_small_segments)."""
    out = model.render_image(params, K, c2w, height, width, norm, field_cfg,
                             labels=model.has_labels(params), chunk=chunk)
    res = {"rgb": np.clip(out["rgb"], 0, 1), "depth": out["depth"]}
    if "semantic" in out:
        res["semantic"], res["instance"] = drop_small_segments(*panoptic_from_probs(
            out["semantic"], out["instance"], thing_mask, instance_class=instance_class),
            thing_mask, min_segment_share)
    return res


# regula falsi in rounds of this many iterations, the rays done dropped between rounds: most
# converge in 2-4, a chunk's slowest ray in up to 11 (room, docs/method.md), and one round
# for the whole chunk ran all its rays that long; at most REFINE_MAX_ITER in all
REFINE_ROUND = 4
REFINE_MAX_ITER = 10 * REFINE_ROUND  # whole rounds


@functools.lru_cache(maxsize=8)
def _trace_fns(spec: FieldSpec, round_steps: int, tol: float):
    """Jitted (init, march round_steps, bracket, refine round) of the field's SDF; params
    are arguments."""
    def sdf_of(params):
        return lambda x: model.sdf(params, x, spec)

    init = jax.jit(lambda params, o, d, near: march_init(sdf_of(params), o, d, near))
    step = jax.jit(lambda params, o, d, st, far, min_step: march(
        sdf_of(params), o, d, st, far, min_step, n_steps=round_steps))
    bracket = jax.jit(bracket_of)
    fin = jax.jit(lambda params, o, d, br: regula_falsi(sdf_of(params), o, d, br, tol=tol,
                                                         max_iter=REFINE_ROUND))
    return init, step, bracket, fin


def _in_chunks(fn, idx: np.ndarray, chunk: int, *rows):
    """fn(*[r[sel] for r in rows]) over idx in fixed-size chunks (few shapes, no recompiles).

    rows: pytrees of host arrays [R, ...]; returns the outputs for idx, concatenated.
    """
    small = max(chunk // 8, 1)
    outs, i = [], 0
    while i < len(idx):
        size = chunk if len(idx) - i > chunk // 2 else small
        sel = idx[i:i + size]
        padded = np.concatenate([sel, np.full(size - len(sel), sel[0])])
        args = [jax.tree.map(lambda a: a[padded], r) for r in rows]
        out = jax.device_get(fn(*args))
        outs.append(jax.tree.map(lambda a: a[:len(sel)], out))
        i += size
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


def trace_rays(params: dict, spec: FieldSpec, origins: np.ndarray, dirs: np.ndarray,
               near: float, far: np.ndarray, *, n_steps: int = 96, round_steps: int = 12,
               chunk: int = 8192, tol: float = 1e-5, stop: np.ndarray | None = None,
               start: np.ndarray | None = None,
               fine: tuple[float, float] | None = None) -> SurfaceHits:
    """First surface of the field along rays (normalised origins, dirs float [R, 3], far [R]).

    The same march as geometry.surface.trace_surface with n_steps, but run in rounds of
    round_steps on the rays still marching only (host-side compaction): converged rays stop
    costing SDF queries, which is most of them after a few rounds. stop float [R] <= far:
    the march ends there (no surface beyond, e.g. near_surface_end), its steps still those
    of [near, far], so it finds what the full march finds before stop. start float [R]: a
    ray with start >= near has a guide and begins there (no surface before it, e.g. a mesh
    raster's depth less a margin); one below near has none and begins at near. The smallest
    step is that of [near, far], except that with fine = (step, span) a guided ray takes
    steps down to min(that step, step) while it is within span of its start: a guide says a
    surface is there, and a step longer than a thing jumps over it (a street's 100 m ray
    steps >= 1 m; a pole is 15 cm). t units; host arrays.
    """
    init, step, bracket, fin = _trace_fns(spec, int(round_steps), float(tol))
    origins = np.asarray(origins, np.float32)
    dirs = np.asarray(dirs, np.float32)
    far = np.asarray(far, np.float32)
    near_a = np.full(len(origins), near, np.float32)
    min_step = np.asarray(default_min_step(near_a, far, n_steps), np.float32)
    fine_until = None
    if start is not None:
        start = np.asarray(start, np.float32)
        guided = start >= near_a
        near_a = np.clip(start, near_a, far)
        if fine is not None:
            fine_until = np.where(guided, near_a + np.float32(fine[1]), -np.inf)
            fine_min_step = np.minimum(min_step, np.float32(fine[0]))
    miss_t = far
    if stop is not None:
        far = np.minimum(np.asarray(stop, np.float32), far)  # the march's end from here on
    everything = np.arange(len(origins))
    if not len(origins):
        z = np.zeros(0, np.float32)
        return SurfaceHits(t=z, hit=z.astype(bool), points=np.zeros((0, 3), np.float32))
    state = _in_chunks(lambda o, d, n: init(params, o, d, n), everything, chunk,
                       origins, dirs, near_a)

    def march_rows(st):  # the step of each ray: finer near a guided start
        steps = min_step if fine_until is None else np.where(
            st.t < fine_until, fine_min_step, min_step).astype(np.float32)
        return origins, dirs, far, steps

    state = _in_rounds(lambda o, d, f, m, st: step(params, o, d, st, f, m), state,
                       lambda st: st.done(far), march_rows,
                       rounds=-(-int(n_steps) // int(round_steps)), chunk=chunk)
    t = miss_t.copy()
    found = np.flatnonzero(state.found)
    if len(found):  # refine the bracketed rays only, in rounds; the rest miss at far
        br = _in_chunks(bracket, found, chunk, state, far)  # [len(found)], fixed shapes
        o_found, d_found = origins[found], dirs[found]
        br = _in_rounds(lambda o, d, b: fin(params, o, d, b), br, lambda b: b.done,
                        lambda b: (o_found, d_found), rounds=REFINE_MAX_ITER // REFINE_ROUND,
                        chunk=chunk)
        t[found] = br.t
    return SurfaceHits(t=t, hit=np.asarray(state.found),
                       points=origins + t[:, None] * dirs)


def _in_rounds(fn, state, done: Callable, rows_of: Callable, *, rounds: int, chunk: int):
    """state after up to `rounds` calls of fn(*rows, state) on its rays not done(state) only
    (host-side compaction: a converged ray stops costing SDF queries).

    state: pytree of host arrays [R, ...]; done(state) -> bool [R]; rows_of(state) -> the
    other row arrays [R, ...] fn takes, in order; fn returns the new state of its rays.
    """
    for _ in range(rounds):
        active = np.flatnonzero(~done(state))
        if not len(active):
            break
        sub = _in_chunks(fn, active, chunk, *rows_of(state), state)
        state = jax.tree.map(lambda a, b: _put(a, active, b), state, sub)
    return state


def _put(full: np.ndarray, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = np.array(full)
    out[idx] = values
    return out


@functools.lru_cache(maxsize=8)
def _sky_fn(spec: FieldSpec):
    return jax.jit(lambda params, d: model.sky_color(params, d, spec))


@dataclasses.dataclass(frozen=True)
class EmptySpace:
    """Cells of the tracing cube [-1, 1]^3 (normalised) near which the field may have its
    surface; rays find surfaces only while they pass such cells (sky rays pass none).

    The SDF is evaluated coarse to fine as for meshing (geometry.grid.evaluate_grid: block
    centres, then every point of the blocks within `margin` half-diagonals); a cell may hold
    the surface when it is refined and its nearest-to-zero corner's |sdf| is within margin
    half-diagonals (so is every zero's nearest corner if the SDF's slope is at most margin),
    or its corners change sign. That set is dilated by one cell ("near"), so samples half a
    cell apart find every such cell a ray passes; `clear` is each cell's chessboard distance
    (in cells) to the nearest near cell, so a march may jump through empty space.
    """

    clear: np.ndarray  # int16 [n, n, n], cell (i, j, k) spans -1 + cell * [i, i + 1] etc.
    cell: float  # cell edge, normalised units
    margin: float  # the largest SDF slope assumed (|grad sdf| <= margin)
    num_queries: int  # SDF points evaluated to build it

    @property
    def near(self) -> np.ndarray:
        """bool [n, n, n]: the cells near the surface (dilated by one)."""
        return self.clear == 0


def empty_space(params: dict, field_cfg, *, cells: int, block: int, margin: float,
                chunk: int = 65536) -> EmptySpace:
    """The EmptySpace of a field on cells^3 cells of [-1, 1]^3 (cells a multiple of block)."""
    if cells < 1 or block < 2 or block % 2 or cells % block:
        raise ValueError(f"config.association.sky_cells={cells} must be a positive multiple "
                         f"of config.geometry.block={block} (even)")
    spec = FieldSpec.from_config(field_cfg)
    cell = 2.0 / cells
    grid = evaluate_grid(_grid_sdf(spec), GridSpec(origin=np.full(3, -1.0), voxel=cell,
                                                   shape=(cells + 1,) * 3, block=block),
                         chunk=chunk, margin=margin, params=params)
    maybe = _maybe_surface(grid.values, grid.cells[:-1, :-1, :-1],
                           margin * math.sqrt(3.0) / 2 * cell)
    near = ndimage.binary_dilation(maybe, np.ones((3, 3, 3), bool))  # by one cell
    # chessboard distance (cells) to the nearest near cell: a march jumps through empty space
    clear = (ndimage.distance_transform_cdt(~near, metric="chessboard") if near.any()
             else np.full(near.shape, cells))
    return EmptySpace(clear=np.minimum(clear, np.iinfo(np.int16).max).astype(np.int16),
                      cell=cell, margin=float(margin), num_queries=int(grid.num_queries))


def _maybe_surface(values: np.ndarray, refined: np.ndarray, bound: float) -> np.ndarray:
    """bool [n, n, n]: refined cells whose corner values [n+1]^3 allow a zero (see EmptySpace)."""
    n = refined.shape[0]
    corner = [values[i:i + n, j:j + n, k:k + n] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    lo, hi, closest = corner[0].copy(), corner[0].copy(), np.abs(corner[0])
    for c in corner[1:]:  # pairwise, in place: no [8, n, n, n] stack
        np.minimum(lo, c, out=lo)
        np.maximum(hi, c, out=hi)
        np.minimum(closest, np.abs(c), out=closest)
    return refined & ((closest <= bound) | ((lo <= 0) & (hi >= 0)) | ~np.isfinite(closest))


@functools.lru_cache(maxsize=8)
def _grid_sdf(spec: FieldSpec):
    return lambda params, x: model.sdf(params, x, spec)


@functools.lru_cache(maxsize=8)
def _point_sdf(spec: FieldSpec):
    return jax.jit(_grid_sdf(spec))


@functools.lru_cache(maxsize=8)
def _near_end_fn(n_iter: int):
    """Jitted float32 [R]: where each ray leaves the last near cell on [near, far] (near: none).

    Marches back from far. From a cell `c` cells (chessboard) from the nearest near cell, no
    point within c - 1 cells lies in a near cell, so the march jumps that far (at least half
    a cell, the sampling that the one-cell dilation covers) until it lands in a near cell or
    passes near. Rays not settled after n_iter jumps keep their t (an end past the truth).
    """
    def run(clear, cell, o, d, near, far):
        n = clear.shape[0]
        per_t = jnp.linalg.norm(d, axis=-1) / cell  # cells per unit t

        def body(_, carry):
            t, done = carry
            x = o + t[:, None] * d
            ijk = jnp.clip(jnp.floor((x + 1.0) / cell).astype(jnp.int32), 0, n - 1)
            c = clear[ijk[:, 0], ijk[:, 1], ijk[:, 2]].astype(jnp.float32)
            done = done | (c == 0) | (t <= near)
            jump = jnp.maximum(c - 1.0, 0.5) / per_t
            return jnp.where(done, t, jnp.maximum(t - jump, near)), done

        t, done = jax.lax.fori_loop(0, n_iter, body, (far, jnp.zeros(far.shape, bool)))
        at_near = done & (t <= near)
        return jnp.where(at_near, near, jnp.minimum(t + 0.5 / per_t, far))

    return jax.jit(run)


def near_surface_end(empty: EmptySpace, origins: np.ndarray, dirs: np.ndarray, near: float,
                     far: np.ndarray, *, chunk: int = 8192, n_iter: int = 64) -> np.ndarray:
    """float32 [R]: the ray parameter after which rays (normalised origins, dirs [R, 3], on
    [near, far [R]]) pass no cell near the surface; near for rays that pass none.
    Table look-ups only (n_iter jumps of a march back from far), no SDF query."""
    if not len(origins):
        return np.zeros(0, np.float32)
    fn = _near_end_fn(int(n_iter))
    clear = jnp.asarray(empty.clear)
    cell = jnp.float32(empty.cell)
    near_a = np.full(len(origins), near, np.float32)
    return _in_chunks(lambda o, d, n, f: fn(clear, cell, o, d, n, f), np.arange(len(origins)),
                      chunk, np.asarray(origins, np.float32), np.asarray(dirs, np.float32),
                      near_a, np.asarray(far, np.float32))


def _sky_free_stop(params: dict, spec: FieldSpec, empty: EmptySpace, origin: np.ndarray,
                   dirs: np.ndarray, near: float, far: np.ndarray, *,
                   chunk: int) -> np.ndarray:
    """float32 [R]: where the march of rays from one origin [3] may end (near = sky, untraced).

    Past near_surface_end no cell near the surface is left. Before it, the ball of radius
    |sdf(origin)| / margin around the camera holds no surface either (one SDF query): rays
    whose near-surface stretch lies inside that ball (sky seen from beside the road) are sky.
    """
    stop = near_surface_end(empty, np.broadcast_to(origin, dirs.shape), dirs, near, far,
                            chunk=chunk)
    s_cam = np.asarray(_point_sdf(spec)(params, jnp.asarray(origin, jnp.float32)[None]))[0]
    free = abs(float(s_cam)) / empty.margin  # normalised units
    inside = stop * np.linalg.norm(dirs, axis=-1) < free
    return np.where(inside, np.float32(near), stop).astype(np.float32)


def trace_pixels(params: dict, norm: SceneNorm, field_cfg, K: np.ndarray, c2w: np.ndarray,
                 uv: np.ndarray, *, near_m: float = 0.05, n_steps: int = 96,
                 chunk: int = 8192, empty: EmptySpace | None = None,
                 start_m: np.ndarray | None = None,
                 fine_m: tuple[float, float] | None = None) -> tuple[SurfaceHits, np.ndarray]:
    """Sphere-traced hits of pixels uv float [P, 2] of one camera, and their world rays [P, 3].

    hits.t is the z-depth in metres of each hit (rays are K^-1 [u, v, 1], so t is z); rays
    that leave the scene box first miss. With `empty`, rays that pass no cell near the
    surface miss at far without being traced (sky costs table look-ups only). start_m float
    [P]: z-depth m where each pixel's march begins (below near_m: no guide, at near_m);
    fine_m (step, span) m: trace_rays' fine for the pixels with a guide.
    """
    spec = FieldSpec.from_config(field_cfg)
    d_world = camera.camera_dirs(K, uv) @ np.asarray(c2w, np.float64)[:3, :3].T
    origin = (np.asarray(c2w, np.float64)[:3, 3] - norm.center) / norm.scale
    dirs = d_world / norm.scale
    far = np.asarray(box_exit(jnp.asarray(origin, jnp.float32)[None],
                              jnp.asarray(dirs, jnp.float32)))
    origins = np.broadcast_to(origin, (len(uv), 3))
    stop = None if empty is None else _sky_free_stop(params, spec, empty, origin, dirs,
                                                     near_m, far, chunk=chunk)
    traced = np.arange(len(uv)) if stop is None else np.flatnonzero(stop > near_m)
    # from a guided start most rays bracket their surface in one or two steps: short rounds
    sub = trace_rays(params, spec, origins[traced], dirs[traced], near_m, far[traced],
                     n_steps=n_steps, round_steps=12 if start_m is None else 3,
                     chunk=chunk, tol=1e-4,  # 1e-4 x scale: < 1 mm indoors
                     stop=None if stop is None else stop[traced],
                     start=None if start_m is None else np.asarray(start_m)[traced],
                     fine=fine_m)
    t, hit = far.astype(np.float32), np.zeros(len(uv), bool)
    points = (origins + far[:, None] * dirs).astype(np.float32)
    t[traced], hit[traced], points[traced] = sub.t, sub.hit, sub.points
    return SurfaceHits(t=t, hit=hit, points=points), d_world


def fill_depth_holes(params: dict, norm: SceneNorm, field_cfg, K: np.ndarray, c2w: np.ndarray,
                     depth: np.ndarray, *, empty: EmptySpace | None = None) -> np.ndarray:
    """float32 [H, W] z-depth m: `depth` with its holes (<= 0) sphere-traced from the field.

    Only the hole pixels are traced; those whose ray hits nothing (sky) stay 0. With `empty`
    (empty_space of the same params), holes whose ray passes no cell near the surface are
    sky at once, untraced.
    """
    depth = np.asarray(depth, np.float32)
    holes = np.flatnonzero(~(depth > 0).reshape(-1))
    out = depth.reshape(-1).copy()
    if holes.size:
        uv = camera.pixel_grid(*depth.shape).reshape(-1, 2)[holes]
        hits, _ = trace_pixels(params, norm, field_cfg, K, c2w, uv, empty=empty)
        out[holes] = np.where(hits.hit, hits.t, 0.0)
    return out.reshape(depth.shape)


@dataclasses.dataclass(frozen=True)
class TraceGuide:
    """The field's own mesh (world m), whose raster says where each pixel's march can begin:
    margin_m in front of the nearest face (export.trace_start_voxels), marching from there
    with a smallest step of at most step_m (half a mesh voxel, in z-depth: a step lands
    inside a thing the mesh holds) until 2 margin_m past the start."""

    vertices: np.ndarray  # float [V, 3] world m
    faces: np.ndarray  # int [F, 3]
    margin_m: float
    step_m: float

    @property
    def fine_m(self) -> tuple[float, float]:
        """(step, span) m of the march near the start (trace_pixels' fine_m)."""
        return self.step_m, 2.0 * self.margin_m

    def start_m(self, K: np.ndarray, c2w: np.ndarray, height: int, width: int,
                near_m: float) -> np.ndarray:
        """float32 [H * W] z-depth m to begin each pixel's march: >= near_m where a face is
        (near_m where it is within margin_m of it), 0 where none (no guide: trace_rays)."""
        from panrecon_jax.association.visibility import mesh_depth

        d = mesh_depth(self.vertices, self.faces, K, c2w, (height, width),
                       near_m=near_m).reshape(-1)
        return np.where(d > 0, np.maximum(d - self.margin_m, near_m), 0.0).astype(np.float32)


def override_labels(sem: np.ndarray, ins: np.ndarray, cls: np.ndarray, inst: np.ndarray,
                     thing_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(semantic, instance) int32 [N]: cls / inst [N] where cls > 0 (instance only on thing
    classes), the heads' sem / ins [N] elsewhere."""
    cls = np.asarray(cls, np.int64)
    own = cls > 0
    sem = np.where(own, cls, sem).astype(np.int32)
    ins = np.where(own, np.where(thing_mask[cls], inst, 0), ins).astype(np.int32)
    return sem, ins


def surface_render_fn(params: dict, norm: SceneNorm, field_cfg, thing_mask: np.ndarray, *,
                      near_m: float = 0.05, n_steps: int = 96, chunk: int = 8192,
                      instance_class: np.ndarray | None = None,
                      min_segment_share: float = 0.0, guide: TraceGuide | None = None,
                      point_labels: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
                      | None = None):
    """render_fn(K, c2w, H, W) for export: sphere-traced surface, heads queried at the hit.

    Depth is z-depth in metres (0 where no surface within the scene box); labels need a
    labelled field (stage 2), otherwise only rgb and depth are returned; segments below
    min_segment_share of the view are unlabelled (drop_small_segments). With a guide, each
    ray's march begins just in front of the mesh's raster depth instead of at the camera.
    point_labels(world [N, 3] m) -> (class int [N], instance int [N]): labels of the hit
    points from elsewhere (the association's 3D labels); they replace the heads' wherever
    their class is not 0 (config.export.render_labels).
    """
    spec = FieldSpec.from_config(field_cfg)
    labels = model.has_labels(params)

    def render(K, c2w, height, width):
        uv = camera.pixel_grid(height, width).reshape(-1, 2)
        n = len(uv)
        start = None if guide is None else guide.start_m(K, c2w, height, width, near_m)
        hits, d_world = trace_pixels(params, norm, spec, K, c2w, uv, near_m=near_m,
                                     n_steps=n_steps, chunk=chunk, start_m=start,
                                     fine_m=None if guide is None else guide.fine_m)
        t, hit, p = hits.t, hits.hit, hits.points
        world = norm.to_world(p[hit])
        q = query_points(params, world, norm, spec, view_dirs=d_world[hit], labels=labels)
        rgb = np.zeros((n, 3), np.float32)
        rgb[hit] = q["rgb"]
        if "sky" in params and not hit.all():
            miss = np.flatnonzero(~hit)
            rgb[miss] = _in_chunks(lambda d: _sky_fn(spec)(params, d), miss, chunk,
                                   d_world.astype(np.float32))
        out = {"rgb": rgb.reshape(height, width, 3),
               "depth": np.where(hit, t, 0.0).astype(np.float32).reshape(height, width)}
        if labels:
            sem, ins = panoptic_from_probs(q["semantic_logits"], q["instance_logits"],
                                           thing_mask, instance_class=instance_class)
            if point_labels is not None:
                sem, ins = override_labels(sem, ins, *point_labels(world), thing_mask)
            s_img, i_img = np.zeros(n, np.int32), np.zeros(n, np.int32)
            s_img[hit], i_img[hit] = sem, ins
            out["semantic"], out["instance"] = drop_small_segments(
                s_img.reshape(height, width), i_img.reshape(height, width), thing_mask,
                min_segment_share)
        return out

    return render
