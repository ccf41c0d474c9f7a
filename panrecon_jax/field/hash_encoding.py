"""Multiresolution hash encoding (Instant-NGP) as a pure function of a table and points.

Axis conventions: points `x01` float32 [M, 3] in [0, 1]^3 (the field's x_n mapped by
(x_n + 1) / 2); the table holds every level stacked along its first axis, float32
[rows, F]; `encode_t` gives the feature-major float32 [L * F, M] the heads consume, and
`encode` its transpose [M, L * F]; features are level-major (level 0's F features first).

Level l has resolution N_l = floor(N_min * b^l), b = exp((ln N_max - ln N_min) / (L - 1)),
and (N_l + 1)^3 grid vertices. Coarse levels whose vertices fit the table (T = 2^log2_table
rows) are stored densely (one row per vertex, no collisions); finer levels hash the vertex
with Instant-NGP's primes in explicit uint32 arithmetic into T rows. Level sizes are NumPy
values computed at trace time, so nothing about the layout is traced.

Performance (2-core CPU): one gather of all 8 corners of all levels, level-major
[L, 8, M], beats per-corner or per-level gathers and point-major order; the 8-corner
weighted sum is written as explicit adds because a small-axis `sum` lowers to a slow CPU
reduce; the result stays feature-major (see encode_t).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

# Instant-NGP's spatial-hash primes (the first is 1 so the x axis stays coherent in memory).
PRIMES = (1, 2654435761, 805459861)
INIT_SCALE = 1e-4  # features start uniform in [-1e-4, 1e-4] (Instant-NGP)


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Shape of one feature volume; hashable, so it can be a static jit argument."""

    levels: int  # L in Instant-NGP
    features: int  # F, features per level
    log2_table: int  # log2 T, rows per hashed level
    base_res: int  # N_min, resolution of the coarsest level
    max_res: int  # N_max, resolution of the finest level

    def __post_init__(self):
        if self.levels < 1 or self.features < 1:
            raise ValueError(f"hash grid needs levels >= 1 and features >= 1, got {self}")
        if not 1 <= self.log2_table <= 30:
            raise ValueError(f"hash grid log2_table must be in [1, 30], got {self.log2_table}")
        if not 1 <= self.base_res <= self.max_res:
            raise ValueError(f"hash grid needs 1 <= base_res <= max_res, got {self}")

    @classmethod
    def from_config(cls, cfg) -> "GridSpec":
        """From a config.field.<volume> group (levels, features, log2_table, base_res, max_res)."""
        try:
            return cls(int(cfg.levels), int(cfg.features), int(cfg.log2_table),
                       int(cfg.base_res), int(cfg.max_res))
        except (AttributeError, KeyError) as e:
            raise ValueError(f"hash grid config needs levels, features, log2_table, base_res, "
                             f"max_res: {e}") from None

    @property
    def out_dim(self) -> int:
        return self.levels * self.features


@dataclasses.dataclass(frozen=True)
class Layout:
    """Per-level NumPy layout of the stacked table."""

    resolution: np.ndarray  # int64 [L], N_l
    size: np.ndarray  # int64 [L], rows of level l
    offset: np.ndarray  # int64 [L], first row of level l
    dense: np.ndarray  # bool [L], level stored densely (no hashing)

    @property
    def rows(self) -> int:
        return int(self.offset[-1] + self.size[-1])

    @property
    def num_dense(self) -> int:
        return int(self.dense.sum())


def layout(spec: GridSpec) -> Layout:
    """Level resolutions, sizes and offsets (NumPy, trace time)."""
    L = spec.levels
    growth = np.exp((np.log(spec.max_res) - np.log(spec.base_res)) / (L - 1)) if L > 1 else 1.0
    res = np.floor(spec.base_res * growth ** np.arange(L) + 1e-6).astype(np.int64)
    res[-1] = spec.max_res if L > 1 else spec.base_res
    vertices = (res + 1) ** 3
    table = 2 ** spec.log2_table
    dense = vertices <= table
    size = np.where(dense, vertices, table)
    offset = np.concatenate([[0], np.cumsum(size)[:-1]])
    return Layout(res, size, offset, dense)


def init_table(key: jax.Array, spec: GridSpec) -> jax.Array:
    """float32 [rows, F] uniform in [-1e-4, 1e-4]."""
    return jax.random.uniform(key, (layout(spec).rows, spec.features), jnp.float32,
                              -INIT_SCALE, INIT_SCALE)


def _corner_indices(p0: jax.Array, lay: Layout, log2_table: int) -> jax.Array:
    """int32 [L, 8, M] table rows of the 8 cell corners; p0 int32 [L, M, 3] lower corners."""
    nd = lay.num_dense
    corner_bits = [(i & 1, (i >> 1) & 1, (i >> 2) & 1) for i in range(8)]
    parts = []
    if nd:  # dense levels: x + y (N+1) + z (N+1)^2
        q = p0[:nd]
        side = (lay.resolution[:nd] + 1).astype(np.int32)[:, None]
        stride = [np.ones_like(side), side, side * side]
        ax = [[q[..., a] * stride[a], (q[..., a] + 1) * stride[a]] for a in range(3)]
        off = lay.offset[:nd].astype(np.int32)[:, None]
        parts.append(jnp.stack([ax[0][bx] + ax[1][by] + ax[2][bz] + off
                                for bx, by, bz in corner_bits], axis=1))
    if nd < p0.shape[0]:  # hashed levels: (x p0 ^ y p1 ^ z p2) mod T, in uint32
        q = p0[nd:].astype(jnp.uint32)
        primes = [np.uint32(p) for p in PRIMES]
        ax = [[q[..., a] * primes[a], (q[..., a] + np.uint32(1)) * primes[a]] for a in range(3)]
        mask = np.uint32(2 ** log2_table - 1)
        off = lay.offset[nd:].astype(np.int32)[:, None]
        parts.append(jnp.stack([((ax[0][bx] ^ ax[1][by] ^ ax[2][bz]) & mask).astype(jnp.int32)
                                + off for bx, by, bz in corner_bits], axis=1))
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=0)


def _materialize(x: jax.Array) -> jax.Array:
    """x [M, 3] through an exact identity matmul, so XLA computes the points once.

    XLA CPU fuses a gather's elementwise producers into the gather loop and recomputes them
    for every corner and feature (for importance samples: the whole inverse-CDF search).
    A dot is never fused into that loop, so its output is materialised (~10% on the step).
    """
    return jax.lax.dot_general(x, jnp.eye(3, dtype=x.dtype), (((1,), (0,)), ((), ())),
                               precision=jax.lax.Precision.HIGHEST)


def _gather_rows(table: jax.Array, idx: jax.Array) -> jax.Array:
    """table [rows, F] rows at idx int32 [...] (all in range): [..., F].

    lax.gather itself, not jnp indexing, which wraps negative indices with a select whose
    [L * 8 * M] index copy the table gradient's scatter then materialises (~2 % of a step).
    """
    dims = jax.lax.GatherDimensionNumbers(offset_dims=(idx.ndim,), collapsed_slice_dims=(0,),
                                          start_index_map=(0,))
    return jax.lax.gather(table, idx[..., None], dims, (1, table.shape[1]),
                          mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def encode_t(table: jax.Array, x01: jax.Array, spec: GridSpec) -> jax.Array:
    """Feature-major hash-grid features float32 [L * F, M] of points x01 float32 [M, 3] in [0, 1].

    The layout the MLP heads consume (heads.mlp_apply_parts): every loop over the gathered
    corners then runs level by level with the points innermost, which keeps each level's
    table rows cache-resident and the gather, its derivative in x01 and the transposed
    scatter all sequential in the index array. A point-major [M, L * F] result instead
    makes XLA fuse a transpose into the gather loop and is 2-3x slower on CPU.
    Points outside [0, 1]^3 are clamped to the box. Differentiable in `table` and `x01`.
    """
    lay = layout(spec)
    if table.shape != (lay.rows, spec.features):
        raise ValueError(f"hash table must be [{lay.rows}, {spec.features}] for {spec}, "
                         f"got {table.shape}")
    if x01.ndim != 2 or x01.shape[-1] != 3:
        raise ValueError(f"hash encoding points must be [M, 3], got {x01.shape}")
    res = jnp.asarray(lay.resolution, jnp.float32)[:, None, None]
    pos = res * _materialize(jnp.clip(x01, 0.0, 1.0))[None]  # [L, M, 3]
    p0 = jnp.clip(jnp.floor(jax.lax.stop_gradient(pos)), 0.0, res - 1.0)
    frac = pos - p0  # [L, M, 3] in [0, 1]
    idx = _corner_indices(p0.astype(jnp.int32), lay, spec.log2_table)  # [L, 8, M]
    feats = _gather_rows(table, idx)  # [L, 8, M, F]
    fx, fy, fz = frac[..., 0], frac[..., 1], frac[..., 2]
    wx, wy, wz = (1.0 - fx, fx), (1.0 - fy, fy), (1.0 - fz, fz)
    out = None
    for i in range(8):  # explicit adds: a small-axis reduce is slow on CPU
        w = (wx[i & 1] * wy[(i >> 1) & 1] * wz[(i >> 2) & 1])[:, None, :]  # [L, 1, M]
        term = w * jnp.moveaxis(feats[:, i], -1, 1)  # [L, F, M]
        out = term if out is None else out + term
    return out.reshape(spec.out_dim, x01.shape[0])


def encode(table: jax.Array, x01: jax.Array, spec: GridSpec) -> jax.Array:
    """Point-major features float32 [M, L * F] (level-major within a row); see encode_t."""
    return encode_t(table, x01, spec).T
