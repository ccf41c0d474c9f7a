"""SDF on a regular grid, coarse to fine, in fixed-size chunks (one compiled shape).

Conventions: the grid lives in normalised coordinates x_n (docs/conventions.md); point
(i, j, k) sits at `origin + (i, j, k) * voxel`; arrays are indexed [i, j, k] = [x, y, z].
Cells are grouped in cubic blocks of `block` (even) cells. The SDF is first evaluated at
the block centres (the coarse grid); a block is refined (all its (block + 1)^3 points
evaluated) when |sdf(centre)| is within `margin` half block diagonals, or later when its
points show a sign change; the points of other blocks take their block's centre value,
which has the right sign for marching cubes. `sdf_fn(x_n: [M, 3]) -> [M]` (or
`sdf_fn(params, x_n)` when `params` is given, so that new parameters of the same shapes
reuse the compiled query) returns the SDF in normalised units.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.data.scene import SceneNorm

SdfFn = Callable[..., jax.Array]
_EVALUATORS: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Where the grid points are: origin float64 [3] and voxel (normalised units), shape."""

    origin: np.ndarray  # normalised coords of point (0, 0, 0)
    voxel: float  # spacing between neighbouring points, normalised units
    shape: tuple[int, int, int]  # points per axis; shape - 1 is a multiple of block
    block: int  # cells per block edge

    @property
    def blocks(self) -> tuple[int, int, int]:
        return tuple((s - 1) // self.block for s in self.shape)

    def points(self, ijk: np.ndarray) -> np.ndarray:
        """Normalised coordinates float64 [..., 3] of integer grid indices ijk [..., 3]."""
        return self.origin + np.asarray(ijk, np.float64) * self.voxel


@dataclasses.dataclass(frozen=True)
class SdfGrid:
    """SDF values on a GridSpec and which points / cells were evaluated at full resolution."""

    spec: GridSpec
    values: np.ndarray  # float32 [nx, ny, nz], normalised units
    fine: np.ndarray  # bool [nx, ny, nz], point evaluated at full resolution
    cells: np.ndarray  # bool [nx, ny, nz], cell with corner (i, j, k) is in a refined block
    num_queries: int  # SDF points evaluated (coarse + fine, padding excluded)


def grid_spec(norm: SceneNorm, *, resolution: int, block: int = 4) -> GridSpec:
    """Grid over the SceneNorm box with `resolution` points along its longest axis.

    The voxel is isotropic; each axis is rounded up to whole blocks and the grid is
    centred on the box (it overhangs by under one block).
    """
    if resolution < 2:
        raise ValueError(f"geometry.mesh_resolution must be >= 2, got {resolution}")
    if block < 1:
        raise ValueError(f"geometry block must be >= 1 cells, got {block}")
    lo = np.asarray(norm.to_normalized(norm.bounds_min), np.float64)
    hi = np.asarray(norm.to_normalized(norm.bounds_max), np.float64)
    extent = hi - lo
    if not np.all(np.isfinite(extent)) or extent.max() <= 0:
        raise ValueError(f"SceneNorm box is empty or not finite: "
                         f"{norm.bounds_min} .. {norm.bounds_max}")
    voxel = float(extent.max() / (resolution - 1))
    cells = np.maximum(np.ceil(extent / voxel - 1e-6), 1).astype(int)
    nb = -(-cells // block)
    shape = tuple(int(n * block + 1) for n in nb)
    if math.prod(shape) >= 2**31:
        raise ValueError(f"grid of {shape} points is too large for int32 indices; "
                         "lower geometry.mesh_resolution")
    centre = (lo + hi) / 2
    origin = centre - (np.asarray(shape) - 1) * voxel / 2
    return GridSpec(origin=origin, voxel=voxel, shape=shape, block=block)


def _evaluator(sdf_fn: SdfFn, with_params: bool):
    """The jitted chunk query for sdf_fn, cached so repeated extractions never retrace."""
    try:
        cache = _EVALUATORS.setdefault(sdf_fn, {})
    except TypeError:  # not weak-referenceable: no cache
        cache = {}
    if with_params not in cache:
        def query(params, flat, dims, origin, voxel):
            k = flat % dims[2]
            j = (flat // dims[2]) % dims[1]
            i = flat // (dims[1] * dims[2])
            ijk = jnp.stack([i, j, k], axis=-1).astype(jnp.float32)
            x = origin[None, :] + ijk * voxel
            out = sdf_fn(params, x) if with_params else sdf_fn(x)
            return jnp.reshape(out, (flat.shape[0],)).astype(jnp.float32)
        cache[with_params] = jax.jit(query)
    return cache[with_params]


def query_points(sdf_fn: SdfFn, spec: GridSpec, flat: np.ndarray, *, chunk: int,
                 params: Any = None) -> np.ndarray:
    """SDF float32 [P] at flat grid indices int [P], in fixed chunks (last one padded)."""
    if chunk < 1:
        raise ValueError(f"geometry.chunk must be >= 1, got {chunk}")
    fn = _evaluator(sdf_fn, params is not None)
    flat = np.asarray(flat, np.int32)
    dims = jnp.asarray(spec.shape, jnp.int32)
    origin = jnp.asarray(spec.origin, jnp.float32)
    voxel = jnp.float32(spec.voxel)
    outs = []
    for start in range(0, len(flat), chunk):
        part = flat[start:start + chunk]
        if len(part) < chunk:
            part = np.pad(part, (0, chunk - len(part)))
        outs.append(fn(params, part, dims, origin, voxel))  # dispatched async
    if not outs:
        return np.zeros(0, np.float32)
    return np.concatenate([np.asarray(o) for o in outs])[:len(flat)]


def _flat_index(spec: GridSpec, i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
    _, ny, nz = spec.shape
    return ((i[:, None, None] * ny + j[None, :, None]) * nz + k[None, None, :]).reshape(-1)


def _closure_points(blocks: np.ndarray, spec: GridSpec) -> np.ndarray:
    """bool [nx, ny, nz]: every point of the (block + 1)^3 closures of `blocks` [bx, by, bz]."""
    b = spec.block
    nx, ny, nz = spec.shape
    cells = blocks.repeat(b, 0).repeat(b, 1).repeat(b, 2)
    pts = np.zeros(spec.shape, bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                pts[dx:nx - 1 + dx, dy:ny - 1 + dy, dz:nz - 1 + dz] |= cells
    return pts


def _block_reduce(values: np.ndarray, block: int, op) -> np.ndarray:
    """op (np.minimum / np.maximum) over each block's closure: [b*B+1]^3 -> [b]^3."""
    out = values
    for axis in range(3):
        a = np.moveaxis(out, axis, 0)
        nb = (a.shape[0] - 1) // block
        inner = op.reduce(a[:-1].reshape(nb, block, *a.shape[1:]), axis=1)
        out = np.moveaxis(op(inner, a[block::block]), 0, axis)
    return out


def refine_blocks(coarse: np.ndarray, *, half_diag: float, margin: float) -> np.ndarray:
    """bool [bx, by, bz]: blocks whose centre SDF [bx, by, bz] is within margin half-diagonals.

    For a true SDF a block holds the zero level only if |sdf(centre)| <= half its diagonal;
    margin > 1 leaves slack for learned SDFs whose gradient norm exceeds 1.
    """
    return ~(np.abs(coarse) > margin * half_diag)  # nan -> refine


def evaluate_grid(sdf_fn: SdfFn, spec: GridSpec, *, chunk: int, margin: float = 1.5,
                  coarse_to_fine: bool = True, params: Any = None,
                  max_grow: int = 16) -> SdfGrid:
    """SDF on every point of `spec`: full resolution near the surface, coarse elsewhere.

    Coarse = one query at each block centre, its value filling the block. After the fine
    pass, any coarse block whose closure shows a sign change (the surface leaves the refined
    region, e.g. where a learned SDF overestimates distance) is refined too, up to
    `max_grow` rounds, so masked marching cubes sees every crossing of the final values.
    """
    nx, ny, nz = spec.shape
    b = spec.block
    if not coarse_to_fine:
        flat = np.arange(nx * ny * nz, dtype=np.int32)
        values = query_points(sdf_fn, spec, flat, chunk=chunk, params=params)
        cells = np.zeros(spec.shape, bool)
        cells[:-1, :-1, :-1] = True
        return SdfGrid(spec, values.reshape(spec.shape), np.ones(spec.shape, bool), cells,
                       len(flat))
    if b % 2:
        raise ValueError(f"coarse-to-fine needs an even geometry.block (block centres on the "
                         f"grid), got {b}")
    nb = spec.blocks
    ci, cj, ck = (b // 2 + b * np.arange(n) for n in nb)
    coarse = query_points(sdf_fn, spec, _flat_index(spec, ci, cj, ck), chunk=chunk,
                          params=params).reshape(nb)
    num_queries = coarse.size
    active = refine_blocks(coarse, half_diag=math.sqrt(3) * b / 2 * spec.voxel, margin=margin)
    oi, oj, ok = (np.minimum(np.arange(n) // b, m - 1) for n, m in zip(spec.shape, nb))
    values = coarse[oi[:, None, None], oj[None, :, None], ok[None, None, :]]
    fine = np.zeros(spec.shape, bool)
    new = active
    for round_ in range(max_grow + 1):
        todo = _closure_points(new, spec) & ~fine
        flat = np.flatnonzero(todo).astype(np.int32)
        values.reshape(-1)[flat] = query_points(sdf_fn, spec, flat, chunk=chunk, params=params)
        fine |= todo
        num_queries += len(flat)
        if round_ == max_grow:
            break
        lo = _block_reduce(values, b, np.minimum)
        hi = _block_reduce(values, b, np.maximum)
        new = (lo <= 0) & (hi >= 0) & (lo < hi) & ~active
        if not new.any():
            break
        active = active | new
    cells = np.zeros(spec.shape, bool)
    cells[:-1, :-1, :-1] = active.repeat(b, 0).repeat(b, 1).repeat(b, 2)
    return SdfGrid(spec, values, fine, cells, num_queries)
