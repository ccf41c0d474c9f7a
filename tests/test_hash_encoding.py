"""Hash encoding: layout, exact trilinear interpolation, gradients in the points."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st

from panrecon_jax.field import hash_encoding as he

DENSE = he.GridSpec(levels=3, features=2, log2_table=16, base_res=4, max_res=16)  # all dense
HASHED = he.GridSpec(levels=6, features=2, log2_table=10, base_res=4, max_res=256)
M = 64
encode = jax.jit(he.encode, static_argnums=2)  # eager op-by-op is slow under hypothesis


def linear_table(spec: he.GridSpec) -> jnp.ndarray:
    """A dense table whose features at vertex (i, j, k) of level l are (i / N_l, j / N_l)."""
    lay = he.layout(spec)
    assert lay.dense.all()
    rows = []
    for res in lay.resolution:
        s = res + 1
        v = np.arange(s ** 3)
        rows.append(np.stack([(v % s) / res, (v // s % s) / res], axis=-1))
    return jnp.asarray(np.concatenate(rows), jnp.float32)


def test_layout_stores_coarse_levels_dense_and_fine_levels_hashed():
    lay = he.layout(HASHED)
    assert lay.resolution[0] == 4 and lay.resolution[-1] == 256
    assert np.all(np.diff(lay.resolution) > 0)
    vertices = (lay.resolution + 1) ** 3
    np.testing.assert_array_equal(lay.dense, vertices <= 2 ** 10)
    np.testing.assert_array_equal(lay.size, np.where(lay.dense, vertices, 2 ** 10))
    np.testing.assert_array_equal(lay.offset[1:], np.cumsum(lay.size)[:-1])
    assert 0 < lay.num_dense < HASHED.levels
    # the dense levels come first, so a prefix of the levels is dense
    assert lay.dense[:lay.num_dense].all() and not lay.dense[lay.num_dense:].any()


@given(st.floats(-10.0, 10.0, allow_nan=False, width=32),
       st.lists(st.floats(0.0, 1.0, width=32), min_size=3 * M, max_size=3 * M))
def test_constant_grid_interpolates_to_constant(value, coords):
    table = jnp.full((he.layout(HASHED).rows, 2), value, jnp.float32)
    x = jnp.asarray(np.reshape(coords, (M, 3)), jnp.float32)
    out = encode(table, x, HASHED)
    assert out.shape == (M, HASHED.out_dim)
    np.testing.assert_allclose(out, value, rtol=1e-5, atol=1e-5)


@given(st.lists(st.floats(0.0, 1.0, width=32), min_size=3 * M, max_size=3 * M))
def test_linear_dense_grid_reproduces_the_coordinates(coords):
    x = np.reshape(np.asarray(coords, np.float32), (M, 3))
    out = np.asarray(encode(linear_table(DENSE), jnp.asarray(x), DENSE))
    expect = np.tile(x[:, :2], (1, DENSE.levels))  # (x, y) at every level
    np.testing.assert_allclose(out, expect, atol=2e-6)


def test_gradient_in_points_is_exact_for_a_linear_grid():
    x = jax.random.uniform(jax.random.PRNGKey(0), (M, 3), minval=0.01, maxval=0.99)
    table = linear_table(DENSE)
    jac = jax.jit(jax.vmap(jax.jacfwd(lambda p: he.encode(table, p[None], DENSE)[0])))(x)  # [M, 6, 3]
    expect = np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (DENSE.levels, 1))
    np.testing.assert_allclose(jac, np.broadcast_to(expect, jac.shape), atol=1e-4)
    # and reverse mode (what the eikonal term uses) agrees
    g = jax.jit(jax.grad(lambda p: he.encode(table, p, DENSE)[:, 0].sum()))(x)
    np.testing.assert_allclose(g, np.tile([[1.0, 0, 0]], (M, 1)), atol=1e-4)


def test_corner_indices_stay_inside_each_level():
    lay = he.layout(HASHED)
    x = np.concatenate([np.random.default_rng(0).uniform(0, 1, (M - 2, 3)),
                        np.zeros((1, 3)), np.ones((1, 3))]).astype(np.float32)
    res = lay.resolution.astype(np.float32)[:, None, None]
    p0 = np.clip(np.floor(res * x[None]), 0, res - 1).astype(np.int32)
    idx = np.asarray(he._corner_indices(jnp.asarray(p0), lay, HASHED.log2_table))  # [L, 8, M]
    lo = lay.offset[:, None, None]
    hi = (lay.offset + lay.size)[:, None, None]
    assert np.all(idx >= lo) and np.all(idx < hi)


def test_table_gradient_reaches_only_the_touched_rows():
    table = he.init_table(jax.random.PRNGKey(1), HASHED)
    x = jnp.full((1, 3), 0.37)
    g = jax.jit(jax.grad(lambda t: he.encode(t, x, HASHED).sum()))(table)
    touched = np.flatnonzero(np.abs(np.asarray(g)).sum(-1) > 0)
    assert 0 < len(touched) <= 8 * HASHED.levels
    # the trilinear weights of one point sum to one per level and feature
    np.testing.assert_allclose(np.asarray(g).sum(0), [HASHED.levels] * 2, rtol=1e-5)


def test_init_is_small_and_uniform():
    t = np.asarray(he.init_table(jax.random.PRNGKey(2), HASHED))
    assert t.shape == (he.layout(HASHED).rows, 2)
    assert np.abs(t).max() <= he.INIT_SCALE and t.std() > he.INIT_SCALE / 3


def test_wrong_table_shape_is_a_clear_error():
    with pytest.raises(ValueError, match="hash table must be"):
        he.encode(jnp.zeros((10, 2)), jnp.zeros((4, 3)), HASHED)
    with pytest.raises(ValueError, match="base_res <= max_res"):
        he.GridSpec(levels=2, features=2, log2_table=10, base_res=32, max_res=16)


def test_row_gather_and_its_scatter_gradient_match_numpy():
    rng = np.random.default_rng(0)
    table = jnp.asarray(rng.normal(size=(50, 2)), jnp.float32)
    idx = jnp.asarray(rng.integers(0, 50, (3, 8, 7)), jnp.int32)  # repeated rows on purpose
    np.testing.assert_array_equal(he._gather_rows(table, idx), np.asarray(table)[np.asarray(idx)])
    ct = rng.normal(size=(3, 8, 7, 2)).astype(np.float32)
    grad = jax.grad(lambda t: jnp.sum(he._gather_rows(t, idx) * ct))(table)
    want = np.zeros((50, 2), np.float64)
    np.add.at(want, np.asarray(idx), ct)
    np.testing.assert_allclose(grad, want, rtol=1e-5, atol=1e-5)
