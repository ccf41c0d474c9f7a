"""SDF on a regular grid, coarse to fine, in fixed-size chunks (one compiled shape).

Conventions: the grid lives in normalised coordinates x_n (DESIGN section 3); point
(i, j, k) sits at `origin + (i, j, k) * voxel`; arrays are indexed [i, j, k] = [x, y, z].
Cells are grouped in cubic blocks of `block` cells. The SDF is first evaluated at the block
corners (the coarse grid); a block is refined (every point evaluated) when its corners
change sign or the smallest |sdf| of its corners is within `margin` block diagonals; other
points take the value of the nearest coarse point, which has the right sign for marching
cubes. `sdf_fn(x_n: [M, 3]) -> [M]` (or `sdf_fn(params, x_n)` when `params` is given, so
that new parameters of the same shapes reuse the compiled query) returns the SDF in
normalised units.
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


def grid_spec(norm: SceneNorm, *, resolution: int, block: int = 8) -> GridSpec:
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
        raise ValueError(f"SceneNorm box is empty or not finite: {norm.bounds_min} .. {norm.bounds_max}")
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


def refine_blocks(coarse: np.ndarray, *, block_diag: float, margin: float) -> np.ndarray:
    """bool [bx, by, bz]: blocks whose corner values [bx+1, by+1, bz+1] may hold the zero level."""
    bx, by, bz = (s - 1 for s in coarse.shape)
    corners = np.stack([coarse[dx:dx + bx, dy:dy + by, dz:dz + bz]
                        for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    sign_change = (corners.min(0) <= 0) & (corners.max(0) >= 0)
    near = np.abs(corners).min(0) <= margin * block_diag
    return sign_change | near | ~np.isfinite(corners).all(0)


def evaluate_grid(sdf_fn: SdfFn, spec: GridSpec, *, chunk: int, margin: float = 1.5,
                  coarse_to_fine: bool = True, params: Any = None) -> SdfGrid:
    """SDF on every point of `spec`: full resolution near the surface, coarse elsewhere."""
    nx, ny, nz = spec.shape
    b = spec.block
    if not coarse_to_fine:
        flat = np.arange(nx * ny * nz, dtype=np.int32)
        values = query_points(sdf_fn, spec, flat, chunk=chunk, params=params)
        cells = np.zeros(spec.shape, bool)
        cells[:-1, :-1, :-1] = True
        return SdfGrid(spec, values.reshape(spec.shape), np.ones(spec.shape, bool), cells,
                       len(flat))
    ci, cj, ck = (np.arange(0, n, b) for n in spec.shape)
    coarse_flat = _flat_index(spec, ci, cj, ck)
    coarse = query_points(sdf_fn, spec, coarse_flat, chunk=chunk, params=params)
    coarse = coarse.reshape(len(ci), len(cj), len(ck))
    active = refine_blocks(coarse, block_diag=math.sqrt(3) * b * spec.voxel, margin=margin)

    cells = np.zeros(spec.shape, bool)
    cells[:-1, :-1, :-1] = active.repeat(b, 0).repeat(b, 1).repeat(b, 2)
    fine = np.zeros(spec.shape, bool)
    core = cells[:-1, :-1, :-1]
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                fine[dx:nx - 1 + dx, dy:ny - 1 + dy, dz:nz - 1 + dz] |= core
    # far points: the nearest coarse value (ties to the lower corner)
    ri, rj, rk = ((np.arange(n) + (b - 1) // 2) // b for n in spec.shape)
    values = coarse[ri[:, None, None], rj[None, :, None], rk[None, None, :]]
    fine_flat = np.flatnonzero(fine).astype(np.int32)
    values.reshape(-1)[fine_flat] = query_points(sdf_fn, spec, fine_flat, chunk=chunk,
                                                 params=params)
    return SdfGrid(spec, values, fine, cells, len(coarse_flat) + len(fine_flat))
