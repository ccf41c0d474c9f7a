"""Losses against float64 NumPy transcriptions of the paper's formulas; masks; eikonal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st

from panrecon_jax.field import losses

N = 64
TAU, BETA = 0.15, 5.0


def sdf_loss_reference(s: np.ndarray, b: np.ndarray, tau: float, beta: float) -> np.ndarray:
    """Paper: |s - b| if |b| <= tau else max(0, exp(-beta s) - 1, s - b), in float64.

    tau is compared as the float32 the field uses, so b exactly at the threshold agrees.
    """
    s, b = s.astype(np.float64), b.astype(np.float64)
    far = np.maximum(np.maximum(0.0, np.exp(-beta * s) - 1.0), s - b)
    return np.where(np.abs(b) <= np.float64(np.float32(tau)), np.abs(s - b), far)


floats = st.floats(-2.0, 2.0, width=32)


@given(st.lists(floats, min_size=N, max_size=N), st.lists(floats, min_size=N, max_size=N))
def test_sdf_loss_equals_the_paper_formula(s, b):
    s, b = np.asarray(s, np.float32), np.asarray(b, np.float32)
    per, near = jax.jit(losses.sdf_loss_terms, static_argnames=("tau", "beta"))(
        sdf=jnp.asarray(s), b=jnp.asarray(b), tau=TAU, beta=BETA)
    ref = sdf_loss_reference(s, b, TAU, BETA)
    np.testing.assert_allclose(per, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(near, np.abs(b) <= np.float32(TAU))


def test_sdf_loss_means_each_region_over_valid_samples():
    s = jnp.asarray([0.05, 0.0, -0.5, 1.0, 0.3, 7.0])
    b = jnp.asarray([0.1, 0.0, 1.0, 0.5, 0.0, 9.0])
    mask = jnp.asarray([1, 1, 1, 1, 0, 0], bool)
    near, far = losses.sdf_loss(sdf=s, b=b, mask=mask, tau=TAU, beta=BETA)
    ref = sdf_loss_reference(np.asarray(s), np.asarray(b), TAU, BETA)
    np.testing.assert_allclose(near, ref[:2].mean(), rtol=1e-6)
    np.testing.assert_allclose(far, ref[2:4].mean(), rtol=1e-6)
    # free space: a negative SDF is penalised, an SDF above the along-ray bound too
    assert ref[2] > 0 and ref[3] == 0.5


def test_masked_entries_do_not_count_even_when_nan():
    x = jnp.asarray([1.0, 3.0, jnp.nan])
    assert float(losses.masked_mean(x, jnp.asarray([True, True, False]))) == 2.0
    assert float(losses.masked_mean(x, jnp.zeros(3, bool))) == 0.0


def test_analytic_sphere_gives_zero_eikonal_and_radial_normals():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(-1, 1, (N, 3)), jnp.float32)
    sphere = lambda p: jnp.linalg.norm(p, axis=-1) - 0.5
    g = jax.grad(lambda p: jnp.sum(sphere(p)))(x)
    assert float(losses.eikonal(grad=g, mask=jnp.ones(N))) < 1e-10
    radial = np.asarray(x) / np.linalg.norm(np.asarray(x), axis=1, keepdims=True)
    np.testing.assert_allclose(g, radial, atol=1e-6)
    # a scaled SDF is not a distance: eikonal sees it
    g2 = jax.grad(lambda p: jnp.sum(2.0 * sphere(p)))(x)
    np.testing.assert_allclose(losses.eikonal(grad=g2, mask=jnp.ones(N)), 1.0, rtol=1e-5)


def test_eikonal_gradient_is_finite_at_zero_gradient():
    g = jax.grad(lambda v: losses.eikonal(grad=v, mask=jnp.ones(2)))(jnp.zeros((2, 3)))
    assert np.isfinite(np.asarray(g)).all()


@given(st.lists(st.floats(0.0, 1.0, width=32), min_size=2 * N * 3, max_size=2 * N * 3))
def test_pixel_losses_match_numpy(vals):
    v = np.reshape(np.asarray(vals, np.float32), (2, N, 3))
    mask = np.arange(N) % 3 != 0
    np.testing.assert_allclose(
        losses.color_l2(pred=jnp.asarray(v[0]), target=jnp.asarray(v[1]), mask=jnp.asarray(mask)),
        ((v[0] - v[1]) ** 2).sum(-1)[mask].mean(), rtol=1e-5)
    np.testing.assert_allclose(
        losses.depth_l1(pred=jnp.asarray(v[0, :, 0]), target=jnp.asarray(v[1, :, 0]),
                        mask=jnp.asarray(mask)),
        np.abs(v[0, :, 0] - v[1, :, 0])[mask].mean(), rtol=1e-5)
    np.testing.assert_allclose(
        losses.feature_l2(pred=jnp.asarray(v[0]), target=jnp.asarray(v[1]), mask=jnp.asarray(mask)),
        ((v[0] - v[1]) ** 2).sum(-1)[mask].mean(), rtol=1e-5)


def test_cross_entropy_is_minus_log_of_the_labelled_probability():
    probs = jnp.asarray([[0.7, 0.2, 0.1], [0.1, 0.1, 0.5], [0.0, 0.0, 0.0]])  # row 3: empty ray
    labels = jnp.asarray([0, 2, 1])
    got = losses.cross_entropy(probs=probs, labels=labels, mask=jnp.asarray([True, True, False]))
    np.testing.assert_allclose(got, -(np.log(0.7) + np.log(0.5)) / 2, rtol=1e-6)
    empty = losses.cross_entropy(probs=probs, labels=labels, mask=jnp.asarray([False, False, True]))
    assert np.isfinite(float(empty)) and float(empty) > 10  # floored, not inf


def test_class_weights_lift_rare_classes_and_keep_the_loss_scale():
    counts = np.array([500, 9000, 900, 100, 0])  # unknown, three classes, one never labelled
    flat = losses.class_weights(counts, power=0.0, max_weight=10.0)
    np.testing.assert_allclose(flat, [0, 1, 1, 1, 0])  # power 0: the unweighted loss
    w = losses.class_weights(counts, power=1.0, max_weight=100.0)
    share = counts[1:4] / counts[1:4].sum()
    np.testing.assert_allclose(w[1:4] / w[2], [900 / 9000, 1.0, 900 / 100], rtol=1e-5)
    np.testing.assert_allclose(np.sum(share * w[1:4]), 1.0, rtol=1e-5)  # pixel mean 1
    assert w[0] == 0 and w[4] == 0
    capped = losses.class_weights(counts, power=1.0, max_weight=3.0)
    np.testing.assert_allclose(capped[1:4] / capped[2], [1 / 3, 1.0, 3.0], rtol=1e-5)
    half = losses.class_weights(counts, power=0.5, max_weight=100.0)
    np.testing.assert_allclose(half[1:4] / half[2], np.sqrt(w[1:4] / w[2]), rtol=1e-5)
    for bad in ({"power": -1.0, "max_weight": 10.0}, {"power": 1.0, "max_weight": 0.5}):
        with pytest.raises(ValueError, match="power >= 0 and max_weight >= 1"):
            losses.class_weights(counts, **bad)


def test_weighted_cross_entropy_moves_the_optimum_towards_the_rare_label():
    """One point labelled A in 40 % of its rays and B in 60 %: unweighted, the loss is lowest
    at p(A) = 0.4; with A weighted 3x, at 3 * 0.4 / (3 * 0.4 + 0.6) = 2/3, so A wins."""
    labels = jnp.asarray([1] * 4 + [2] * 6)
    mask = jnp.ones(10, bool)
    weight = jnp.asarray([0.0, 3.0, 1.0])
    grid = np.linspace(0.01, 0.99, 981)

    def loss(p_a, w):
        probs = jnp.tile(jnp.asarray([[0.0, p_a, 1.0 - p_a]]), (10, 1))
        return float(losses.cross_entropy(probs=probs, labels=labels, mask=mask,
                                          class_weight=w))

    assert abs(grid[np.argmin([loss(p, None) for p in grid])] - 0.4) < 2e-3
    assert abs(grid[np.argmin([loss(p, weight) for p in grid])] - 2 / 3) < 2e-3
    np.testing.assert_allclose(loss(0.5, weight), -(4 * 3 + 6 * 1) * np.log(0.5) / 10, rtol=1e-6)
    np.testing.assert_allclose(loss(0.5, None), -np.log(0.5), rtol=1e-6)


def test_free_space_term_keeps_pushing_far_below_zero():
    """Beyond -beta s = 10 the exp term is its tangent: finite, with the slope e^10 beta."""
    s = jnp.asarray([-1.0, -2.0, -10.0, -100.0], jnp.float32)
    b = jnp.full_like(s, 5.0)  # far from the surface: the free-space branch
    per, _ = losses.sdf_loss_terms(sdf=s, b=b, tau=TAU, beta=BETA)
    np.testing.assert_allclose(per[:2], np.expm1(-BETA * np.asarray(s[:2], np.float64)),
                               rtol=1e-5)
    grad = jax.grad(lambda x: losses.sdf_loss_terms(sdf=x, b=b, tau=TAU, beta=BETA)[0].sum())(s)
    assert np.all(np.isfinite(per)) and np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad[2:], -BETA * np.exp(10.0), rtol=1e-4)  # never zero


def distortion_reference(w: np.ndarray, m: np.ndarray, d: np.ndarray) -> float:
    """mip-NeRF 360: sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 d_i, per ray, float64 loops."""
    out = 0.0
    for i in range(len(w)):
        out += w[i] ** 2 * d[i] / 3.0
        for j in range(len(w)):
            out += w[i] * w[j] * abs(m[i] - m[j])
    return out


@given(st.integers(0, 2**31 - 1))
def test_distortion_matches_the_double_sum_and_is_lowest_for_one_surface(seed):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 20.0, (3, 12)), axis=-1)
    width = np.diff(t, axis=-1, append=t[:, -1:])
    mid = t + width / 2
    w = rng.dirichlet(np.ones(12), size=3) * rng.uniform(0.2, 1.0, (3, 1))
    mask = np.array([True, True, False])
    got = losses.distortion(weights=jnp.asarray(w, jnp.float32), mid=jnp.asarray(mid, jnp.float32),
                            width=jnp.asarray(width, jnp.float32), mask=jnp.asarray(mask))
    want = np.mean([distortion_reference(w[r], mid[r], width[r]) for r in range(2)])
    np.testing.assert_allclose(float(got), want, rtol=1e-4)
    # the same weight on one interval (a surface) costs less than split over two 5 m apart
    one = np.zeros((1, 12)); one[0, 3] = 0.8
    two = np.zeros((1, 12)); two[0, 3] = two[0, 8] = 0.4
    metres = np.arange(12, dtype=np.float64)[None]  # intervals 1 m apart: 3 and 8 are 5 m
    cost = [float(losses.distortion(weights=jnp.asarray(x, jnp.float32),
                                    mid=jnp.asarray(metres, jnp.float32),
                                    width=jnp.full((1, 12), 0.1, jnp.float32),
                                    mask=jnp.ones(1, bool))) for x in (one, two)]
    assert cost[0] < 0.1 < 2 * 0.4 * 0.4 * 5 <= cost[1]
