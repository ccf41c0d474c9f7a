"""The MLP heads' building blocks against their textbook forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panrecon_jax.field import heads


@pytest.mark.parametrize("beta", [1.0, 100.0])
def test_softplus_beta_matches_softplus_and_its_two_derivatives(beta):
    x = jnp.asarray(np.concatenate([np.linspace(-0.5, 0.5, 2001), [-80.0, 80.0]]) / beta * 10,
                    jnp.float32)
    ours = heads.softplus_beta(beta)
    textbook = lambda v: jax.nn.softplus(beta * v) / beta
    np.testing.assert_allclose(ours(x), textbook(x), rtol=1e-6, atol=1e-7 / beta)
    assert 0.0 in np.asarray(x)  # the kink of max(z, 0): the slope there must be 1/2
    d1 = jax.vmap(jax.grad(ours))(x)  # the sigmoid
    np.testing.assert_allclose(d1, jax.nn.sigmoid(beta * x), rtol=1e-5, atol=1e-7)
    d2 = jax.vmap(jax.grad(jax.grad(ours)))(x)  # beta s (1 - s), what the eikonal uses
    s = jax.nn.sigmoid(beta * x)
    np.testing.assert_allclose(d2, beta * s * (1 - s), rtol=1e-4, atol=1e-6 * beta)
    far = np.asarray(ours(jnp.asarray([-1e30, 1e30, np.nan], jnp.float32)))
    assert far[0] == 0.0 and np.isclose(far[1], 1e30, rtol=1e-6) and np.isnan(far[2])


def test_mlp_apply_parts_equals_mlp_apply_on_the_concatenation():
    key = jax.random.PRNGKey(0)
    layers = heads.mlp_init(key, (3 + 8 + 5, 16, 4))
    m = 37
    x_pm = jax.random.normal(jax.random.PRNGKey(1), (m, 3))
    enc_fm = jax.random.normal(jax.random.PRNGKey(2), (8, m))
    sh_pm = jax.random.normal(jax.random.PRNGKey(3), (m, 5))
    full = jnp.concatenate([x_pm, enc_fm.T, sh_pm], axis=1)
    want = heads.mlp_apply(layers, full, jax.nn.relu)
    got = heads.mlp_apply_parts(layers, [(x_pm, False), (enc_fm, True), (sh_pm, False)],
                                jax.nn.relu)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    one = heads.mlp_apply_parts(layers[:1], [(full.T, True)], jax.nn.relu)
    np.testing.assert_allclose(one, full @ layers[0]["w"] + layers[0]["b"][None, :],
                               rtol=1e-5, atol=1e-5)


def test_mlp_apply_parts_refuses_blocks_that_do_not_fill_the_first_layer():
    layers = heads.mlp_init(jax.random.PRNGKey(0), (6, 4, 1))
    with pytest.raises(ValueError, match="5 features, the first layer takes 6"):
        heads.mlp_apply_parts(layers, [(jnp.zeros((3, 3)), False), (jnp.zeros((2, 3)), True)],
                              jax.nn.relu)
