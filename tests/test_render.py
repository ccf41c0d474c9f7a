"""NeuS alpha, compositing, sampling and the field's ray / image renderer."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import given, strategies as st

from panrecon_jax.config import load_config
from panrecon_jax.data import camera
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.field import model, render, sampling
from panrecon_jax.field.rays import Rays, box_exit, camera_rays, image_rays
from tests.conftest import REPO

R, S = 4, 32
EXTREME = [0.0, 1e-10, 1.0, 1e10, 1e30, -1e-10, -1.0, -1e10, -1e30]
TEMPERATURES = [1e-3, 1.0, 54.6, 1e4, 1e10]


@pytest.fixture(scope="module")
def smoke():
    return load_config(str(REPO / "configs" / "smoke.py"))


def neus_alpha_reference(s: np.ndarray, xi: float) -> np.ndarray:
    """float64 transcription of the paper: max((Phi(s_i) - Phi(s_i+1)) / Phi(s_i), 0)."""
    phi = 1.0 / (1.0 + np.exp(-xi * s.astype(np.float64)))
    a = np.maximum((phi[..., :-1] - phi[..., 1:]) / phi[..., :-1], 0.0)
    return np.concatenate([a, np.zeros_like(a[..., :1])], axis=-1)


weights_fn = jax.jit(lambda s, xi: render.weights_from_alpha(render.neus_alpha(s, xi)))


@given(st.lists(st.floats(-3.0, 3.0, width=32), min_size=R * S, max_size=R * S),
       st.floats(0.1, 200.0))
def test_weights_are_non_negative_and_sum_to_at_most_one(sdf, xi):
    w = np.asarray(weights_fn(jnp.asarray(np.reshape(sdf, (R, S)), jnp.float32), xi))
    assert np.all(w >= 0)
    assert np.all(w.sum(-1) <= 1 + 1e-5)


@given(st.lists(st.floats(-0.5, 0.5, width=32), min_size=R * S, max_size=R * S),
       st.floats(1.0, 50.0))
def test_alpha_matches_float64_reference(sdf, xi):
    s = np.reshape(np.asarray(sdf, np.float32), (R, S))
    got = np.asarray(jax.jit(render.neus_alpha)(jnp.asarray(s), xi))
    np.testing.assert_allclose(got, neus_alpha_reference(s, xi), atol=1e-5)


def test_alpha_and_gradients_are_finite_for_extreme_sdf_and_temperature():
    vals = np.array(EXTREME, np.float32)
    # every ordered pair of extreme values as (s_i, s_i+1)
    pairs = np.stack(np.meshgrid(vals, vals, indexing="ij"), -1).reshape(-1, 2)

    def total(s, xi):
        w = render.weights_from_alpha(render.neus_alpha(s, xi))
        return jnp.sum(w * jnp.arange(2.0)[None, :]) + jnp.sum(render.neus_alpha(s, xi))

    grad = jax.jit(jax.grad(total, argnums=(0, 1)))
    for xi in TEMPERATURES:
        a = np.asarray(render.neus_alpha(jnp.asarray(pairs), jnp.float32(xi)))
        assert np.isfinite(a).all() and (a >= 0).all() and (a <= 1).all(), xi
        gs, gx = grad(jnp.asarray(pairs), jnp.float32(xi))
        assert np.isfinite(np.asarray(gs)).all() and np.isfinite(float(gx)), xi
    # and the learned temperature's own clamp
    for s0 in [-1e30, -10.0, 0.0, 0.4, 10.0, 1e30]:
        assert np.isfinite(float(render.inv_s(jnp.float32(s0))))


def test_sharp_surface_gives_one_hot_weight_and_depth_at_the_crossing():
    t = np.linspace(0.5, 4.0, S, dtype=np.float32)[None].repeat(R, 0)
    cross = np.array([1.03, 2.0, 2.71, 3.5], np.float32)
    sdf = cross[:, None] - t  # positive in front, negative behind
    w = np.asarray(weights_fn(jnp.asarray(sdf), 1e4))
    i = np.argmax(t > cross[:, None], axis=1) - 1  # sample just before the crossing
    np.testing.assert_allclose(w[np.arange(R), i], 1.0, atol=1e-4)
    assert np.all(w.sum(-1) - w[np.arange(R), i] < 1e-4)
    depth = np.asarray(render.composite_scalar(jnp.asarray(w),
                                               render.interval_midpoints(jnp.asarray(t))))
    spacing = t[0, 1] - t[0, 0]
    assert np.all(np.abs(depth - cross) <= spacing)


def test_composite_is_the_weighted_sum():
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 0.05, (R, S)).astype(np.float32)
    v = rng.normal(size=(R, S, 5)).astype(np.float32)
    np.testing.assert_allclose(render.composite(jnp.asarray(w), jnp.asarray(v)),
                               np.einsum("rs,rsc->rc", w, v), rtol=1e-5, atol=1e-6)


def test_box_exit_and_camera_rays_follow_the_camera_conventions():
    o = jnp.zeros((2, 3))
    d = jnp.asarray([[0.5, 0, 0], [0, -0.25, 0.25]])
    np.testing.assert_allclose(box_exit(o, d), [2.0, 4.0], rtol=1e-6)
    K = np.array([[60.0, 0.5, 31.5], [0, 55.0, 23.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    c2w[:3, 3] = [0.3, -0.2, 1.0]
    depth = np.full((48, 64), 2.0, np.float32)
    world = camera.backproject(depth, K, c2w)  # [H*W, 3] row-major pixels
    uv = camera.pixel_grid(48, 64).reshape(-1, 2)
    center, scale = np.array([0.1, 0.0, 1.5]), 2.5
    n = uv.shape[0]
    origin, direction = camera_rays(jnp.asarray(np.tile(K, (n, 1, 1)), jnp.float32),
                                    jnp.asarray(np.tile(c2w, (n, 1, 1)), jnp.float32),
                                    jnp.asarray(uv), jnp.asarray(center, jnp.float32),
                                    jnp.float32(scale))
    x_n = np.asarray(origin + 2.0 * direction)  # t = z-depth in metres
    np.testing.assert_allclose(x_n, (world - center) / scale, atol=1e-5)


def test_coarse_samples_cover_the_band_and_the_ray(smoke):
    sp = sampling.SamplingSpec.from_config(smoke.field.sampling)
    rays = Rays(jnp.zeros((R, 3)), jnp.tile(jnp.asarray([[0.25, 0.0, 0.0]]), (R, 1)),
                jnp.asarray([1.0, 2.5, 0.0, 0.0]), jnp.float32(2.0))
    t = np.asarray(jax.jit(sampling.coarse_samples, static_argnums=2)(
        rays, jax.random.PRNGKey(0), sp))
    assert t.shape == (R, sp.n_coarse) and np.all(np.diff(t, axis=1) >= 0)
    far = 4.0  # box exit at x_n = 1
    assert np.all(t >= sp.near_m - 1e-6) and np.all(t <= far + 1e-5)
    for r, d in enumerate([1.0, 2.5]):
        in_band = np.abs(t[r] - d) <= sp.band_m + 1e-6
        assert in_band.sum() >= sp.n_band
    # rays without depth spread all their samples over [near, far]
    assert np.ptp(t[2]) > 0.8 * (far - sp.near_m)


def test_importance_samples_follow_the_weights():
    t = jnp.tile(jnp.linspace(0.0, 3.0, S)[None], (R, 1))
    w = jnp.zeros((R, S)).at[:, 10].set(1.0)
    ti = np.asarray(jax.jit(sampling.importance_samples, static_argnums=2)(
        t, w, 16, jax.random.PRNGKey(1)))
    lo, hi = float(t[0, 10]), float(t[0, 11])
    assert ti.shape == (R, 16) and np.all(np.diff(ti, axis=1) >= 0)
    assert np.mean((ti >= lo) & (ti <= hi)) > 0.9


@pytest.fixture(scope="module")
def field(smoke):
    """Smoke field with near = 0, so rays without depth sample scale-free ray fractions."""
    spec = model.FieldSpec.from_config(smoke.field)
    spec = dataclasses.replace(spec, sampling=dataclasses.replace(spec.sampling, near_m=0.0))
    params = model.init_field(jax.random.PRNGKey(0), spec, num_classes=5, labels=True)
    return spec, params, model.ray_renderer(spec, labels=True)


CHUNK = 64


def test_render_is_invariant_to_scaling_the_ray_direction(field):
    spec, params, run = field
    k = 2.5
    rng = np.random.default_rng(1)
    o = jnp.asarray(rng.uniform(-0.2, 0.2, (CHUNK, 3)), jnp.float32)
    d = rng.normal(size=(CHUNK, 3))
    d = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True) * 0.3, jnp.float32)
    none = jnp.zeros((CHUNK,), jnp.float32)  # no depth: samples are fractions of [0, far]
    a = run(params, Rays(o, d, none, jnp.float32(2.0)))
    b = run(params, Rays(o, d * k, none, jnp.float32(2.0)))
    for key in ("rgb", "acc", "semantic", "instance", "normal", "feature"):
        np.testing.assert_allclose(a[key], b[key], atol=2e-5, err_msg=key)
    np.testing.assert_allclose(a["depth"], b["depth"] * k, rtol=1e-5)
    assert float(jnp.abs(a["depth"] - a["depth"].mean()).max()) > 0  # not a degenerate field


def test_geometric_init_is_an_inside_out_sphere(smoke):
    spec = dataclasses.replace(model.FieldSpec.from_config(smoke.field), sdf_hidden=128)
    params = model.init_field(jax.random.PRNGKey(3), spec)
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    x = jnp.asarray(dirs * rng.uniform(0.1, 0.9, (64, 1)), jnp.float32)
    s, g = jax.jit(model.sdf_and_grad, static_argnums=2)(params, x, spec)
    r = np.linalg.norm(np.asarray(x), axis=1)
    np.testing.assert_allclose(s, spec.sphere_init_radius - r, atol=0.02)
    cos = np.sum(np.asarray(g) * -dirs, axis=1) / np.linalg.norm(g, axis=1)
    assert np.median(cos) > 0.9  # normals point inwards, towards free space


def test_plane_init_is_the_half_space_above_the_plane(smoke):
    spec = dataclasses.replace(model.FieldSpec.from_config(smoke.field), sdf_hidden=128)
    n = np.array([0.2, -0.3, 0.9])
    n /= np.linalg.norm(n)
    params = model.init_field(jax.random.PRNGKey(3), spec, ground_plane=(*n, -0.15))
    x = jnp.asarray(np.random.default_rng(4).uniform(-1, 1, (256, 3)), jnp.float32)
    s, g = jax.jit(model.sdf_and_grad, static_argnums=2)(params, x, spec)
    # exact for any softplus beta (softplus(u) - softplus(-u) = u), up to the 1e-4 weight noise
    np.testing.assert_allclose(s, np.asarray(x) @ n + 0.15, atol=2e-3)
    np.testing.assert_allclose(np.asarray(g) / np.linalg.norm(g, axis=1, keepdims=True),
                               np.broadcast_to(n, (256, 3)), atol=2e-3)
    # the pairs differ (their kinks sit at different heights), so training can tell them apart
    b = np.asarray(params["sdf"][0]["b"])
    assert len(np.unique(np.round(b, 6))) == len(b)


def test_plane_init_refuses_a_deep_sdf_head(smoke):
    spec = dataclasses.replace(model.FieldSpec.from_config(smoke.field), sdf_layers=2)
    with pytest.raises(ValueError, match="sdf_layers = 1"):
        model.init_field(jax.random.PRNGKey(0), spec, ground_plane=(0.0, 0.0, 1.0, 0.0))


def test_sky_shows_where_rays_pass_everything_and_only_there(smoke):
    spec = dataclasses.replace(model.FieldSpec.from_config(smoke.field), sdf_hidden=128,
                               background="sky")
    params = model.init_field(jax.random.PRNGKey(5), spec, ground_plane=(0.0, 0.0, 1.0, -0.5))
    assert "sky" in params and "sky" not in model.init_field(jax.random.PRNGKey(5), smoke.field)
    n = 16
    rng = np.random.default_rng(3)
    up = rng.normal(size=(n, 3)) * 0.3 + [0, 0, 1]  # away from the ground: nothing to hit
    down = rng.normal(size=(n, 3)) * 0.3 + [0, 0, -1]  # into it
    d = np.concatenate([up, down]) / np.linalg.norm(np.concatenate([up, down]), axis=1)[:, None]
    rays = Rays(jnp.zeros((2 * n, 3), jnp.float32), jnp.asarray(d * 0.2, jnp.float32),
                jnp.zeros((2 * n,), jnp.float32), jnp.float32(1.0))
    out = jax.jit(model.render_rays, static_argnums=3)(params, rays, None, spec)
    acc, rgb = np.asarray(out["acc"]), np.asarray(out["rgb"])
    sky = np.asarray(model.sky_color(params, jnp.asarray(d, jnp.float32), spec))
    assert acc[:n].max() < 1e-3 and acc[n:].min() > 0.99
    np.testing.assert_allclose(rgb[:n], sky[:n], atol=2e-3)
    no_sky = dict(params)
    del no_sky["sky"]
    surface = np.asarray(jax.jit(model.render_rays, static_argnums=3)(
        no_sky, rays, None, dataclasses.replace(spec, background="none"))["rgb"])
    np.testing.assert_allclose(rgb[n:], surface[n:], atol=1e-2)
    assert np.abs(rgb[:n]).min() > 0.0 and np.abs(surface[:n]).max() < 1e-3
    with pytest.raises(ValueError, match="background"):
        dataclasses.replace(spec, background="stars")


def _fit_sky(spec, dirs: np.ndarray, target: np.ndarray, steps: int) -> np.ndarray:
    """The sky head of `spec` fitted by Adam to target colours [M, 3] at dirs [M, 3]."""
    params = {"sky": model.init_field(jax.random.PRNGKey(0), spec)["sky"]}
    opt = optax.adam(1e-2)
    d, y = jnp.asarray(dirs, jnp.float32), jnp.asarray(target, jnp.float32)
    loss = lambda p: jnp.mean((model.sky_color(p, d, spec) - y) ** 2)

    @jax.jit
    def step(p, s):
        g = jax.grad(loss)(p)
        u, s = opt.update(g, s)
        return optax.apply_updates(p, u), s

    state = opt.init(params)
    for _ in range(steps):
        params, state = step(params, state)
    return np.asarray(model.sky_color(params, d, spec))


def test_a_sky_with_hidden_layers_follows_a_sharp_horizon_the_linear_sky_cannot(smoke):
    """A sky that brightens within a few degrees of the horizon, as real skies (and the
    street's) do: the linear SH sky (sky_layers = 0, the old head) is too smooth there."""
    spec = dataclasses.replace(model.FieldSpec.from_config(smoke.field), background="sky",
                               dir_degree=4, sky_hidden=64, sky_layers=2)
    linear = dataclasses.replace(spec, sky_layers=0)
    assert linear.sky_dims() == (16, 3) and spec.sky_dims() == (16, 64, 64, 3)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = np.clip(d[:, 2] / 0.05, 0.0, 1.0)[:, None]  # haze at the horizon, blue 3 degrees up
    target = np.array([0.85, 0.85, 0.8]) * (1 - k) + np.array([0.3, 0.5, 0.9]) * k
    near = np.abs(d[:, 2]) < 0.1
    err = {name: np.sqrt(np.mean((_fit_sky(s, d, target, 600) - target)[near] ** 2))
           for name, s in (("mlp", spec), ("linear", linear))}
    assert err["mlp"] < 0.5 * err["linear"], err
    assert err["mlp"] < 0.05, err


def test_render_image_pads_chunks_and_matches_render_rays(field):
    spec, params, run = field
    K = np.array([[20.0, 0, 8.5], [0, 20.0, 6.5], [0, 0, 1]])
    c2w = np.eye(4)
    norm = SceneNorm(np.zeros(3), 2.0, -np.ones(3), np.ones(3))
    img = model.render_image(params, K, c2w, 13, 17, norm, spec, labels=True, chunk=CHUNK)
    assert img["depth"].shape == (13, 17) and img["rgb"].shape == (13, 17, 3)
    assert img["semantic"].shape == (13, 17, 6) and np.isfinite(img["depth"]).all()
    rays = image_rays(K, c2w, 13, 17, norm.center, norm.scale)
    sel = np.arange(150, 150 + CHUNK)  # a window across row boundaries and chunk borders
    direct = run(params, Rays(rays.origin[sel], rays.direction[sel], rays.depth[sel],
                              rays.scale))
    np.testing.assert_allclose(img["depth"].reshape(-1)[sel], direct["depth"], rtol=1e-5)
    np.testing.assert_allclose(img["semantic"].reshape(-1, 6)[sel], direct["semantic"],
                               atol=1e-6)
    # row-major pixels: the ray of pixel (row 3, col 5) looks along K^-1 [5, 3, 1]
    d = np.asarray(rays.direction).reshape(13, 17, 3)[3, 5]
    expect = camera.camera_dirs(K, np.array([5.0, 3.0])) / norm.scale
    np.testing.assert_allclose(d, expect, rtol=1e-5)


def test_query_points_matches_the_field_in_any_chunking(field):
    from panrecon_jax.geometry.views import query_points

    spec, params, _ = field
    norm = SceneNorm(np.array([1.0, -2.0, 0.5]), 3.0, -np.ones(3), np.ones(3))
    rng = np.random.default_rng(7)
    pts = norm.to_world(rng.uniform(-0.8, 0.8, (53, 3)))
    dirs = rng.normal(size=(53, 3))
    direct = model.query(params, jnp.asarray(norm.to_normalized(pts), jnp.float32),
                         jnp.asarray(dirs / norm.scale, jnp.float32), spec, labels=True)
    for chunk in (8, 64):  # 53 points: full chunks, a short tail, and one padded chunk
        got = query_points(params, pts, norm, spec, view_dirs=dirs, chunk=chunk)
        for key in ("rgb", "grad", "semantic_logits", "instance_logits"):
            np.testing.assert_allclose(got[key], direct[key], rtol=1e-4, atol=1e-5, err_msg=key)
    empty = query_points(params, np.zeros((0, 3)), norm, spec)
    assert empty["rgb"].shape == (0, 3) and empty["semantic_logits"].shape[0] == 0


def test_points_without_view_dirs_are_seen_against_the_sdf_gradient(field):
    """query_points' default (zero dirs, one compiled function with the renders') gives the
    colour seen along -grad, and differs from another view direction's."""
    from panrecon_jax.geometry.views import query_points

    spec, params, _ = field
    norm = SceneNorm(np.zeros(3), 1.0, -np.ones(3), np.ones(3))
    pts = np.random.default_rng(8).uniform(-0.6, 0.6, (40, 3))
    x = jnp.asarray(pts, jnp.float32)
    grad = model.sdf_and_grad(params, x, spec)[1]
    along_grad = model.query(params, x, -grad, spec, labels=True)
    got = query_points(params, pts, norm, spec, chunk=16)
    np.testing.assert_allclose(got["rgb"], along_grad["rgb"], rtol=1e-5, atol=1e-6)
    other = query_points(params, pts, norm, spec, view_dirs=np.tile([0.0, 0.0, 1.0], (40, 1)))
    assert np.abs(other["rgb"] - got["rgb"]).max() > 1e-4


def test_label_heads_on_the_top_samples_drop_only_the_lightest_weight(field):
    """label_samples = k composites labels over a ray's k heaviest samples: every label output
    moves by at most the dropped weight mass (times the largest value), geometry not at all."""
    spec, params, _ = field
    rng = np.random.default_rng(11)
    o = jnp.asarray(rng.uniform(-0.3, 0.3, (CHUNK, 3)), jnp.float32)
    d = rng.normal(size=(CHUNK, 3))
    d = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True) * 0.3, jnp.float32)
    rays = Rays(o, d, jnp.asarray(rng.uniform(0.5, 2.0, CHUNK), jnp.float32), jnp.float32(2.0))
    render_fn = jax.jit(lambda p, sp: model.render_rays(p, rays, None, sp, labels=True),
                        static_argnums=1)
    full = render_fn(params, dataclasses.replace(spec, label_samples=0))  # every sample
    n_samples = full["weights"].shape[1]
    for k in (4, n_samples):
        top = render_fn(params, dataclasses.replace(spec, label_samples=k))
        w = np.sort(np.asarray(full["weights"]), axis=1)
        dropped = w[:, :-k].sum(axis=1) if k < n_samples else np.zeros(CHUNK)
        for key in ("depth", "rgb", "acc"):
            np.testing.assert_array_equal(top[key], full[key], err_msg=key)
        for key in ("semantic", "instance"):
            err = np.abs(np.asarray(top[key]) - np.asarray(full[key])).sum(axis=1)
            assert np.all(err <= dropped + 1e-5), key
        x = o[:, None, :] + full["t"][..., None] * d[:, None, :]  # every sample's point
        per_sample = model.label_heads(params, x.reshape(-1, 3), spec)["feature"]
        feat = float(jnp.abs(per_sample).max())
        err = np.abs(np.asarray(top["feature"]) - np.asarray(full["feature"])).max(axis=1)
        assert np.all(err <= dropped * feat + 1e-5)
        if k == 4:
            assert dropped.max() > 1e-4  # k = 4 really dropped something on this field
            assert np.abs(np.asarray(top["semantic"]) - np.asarray(full["semantic"])).max() > 0


def test_gradient_and_colour_on_the_top_samples_move_colour_by_the_dropped_weight(field):
    """grad_samples = k takes the SDF gradient and the colour at a ray's k heaviest samples:
    depth and weights are unchanged, the gradient is the full one at those samples, and the
    colour (scaled back to the ray's opacity) moves by at most the dropped weight mass."""
    spec, params, _ = field
    spec = dataclasses.replace(spec, label_samples=0)
    rng = np.random.default_rng(12)
    o = jnp.asarray(rng.uniform(-0.3, 0.3, (CHUNK, 3)), jnp.float32)
    d = rng.normal(size=(CHUNK, 3))
    d = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True) * 0.3, jnp.float32)
    rays = Rays(o, d, jnp.asarray(rng.uniform(0.5, 2.0, CHUNK), jnp.float32), jnp.float32(2.0))
    render_fn = jax.jit(lambda p, sp: model.render_rays(p, rays, None, sp), static_argnums=1)
    full = render_fn(params, dataclasses.replace(spec, grad_samples=0))
    n_samples = full["weights"].shape[1]
    k = 4
    top = render_fn(params, dataclasses.replace(spec, grad_samples=k))
    for key in ("depth", "acc", "weights", "sdf"):
        np.testing.assert_allclose(top[key], full[key], rtol=1e-5, atol=1e-6, err_msg=key)
    order = np.argsort(-np.asarray(full["weights"]), axis=1, kind="stable")[:, :k]
    assert top["grad"].shape == (CHUNK, k, 3) and full["grad"].shape == (CHUNK, n_samples, 3)
    np.testing.assert_allclose(top["grad"], np.take_along_axis(
        np.asarray(full["grad"]), order[..., None], axis=1), rtol=1e-4, atol=1e-5)
    w = np.sort(np.asarray(full["weights"]), axis=1)
    dropped = w[:, :-k].sum(axis=1)
    assert dropped.max() > 1e-4  # k = 4 really dropped something on this field
    err = np.abs(np.asarray(top["rgb"]) - np.asarray(full["rgb"])).max(axis=1)
    assert np.all(err <= dropped + 1e-5) and err.max() > 0


def test_small_segments_of_a_view_are_left_unlabelled_and_the_rest_kept():
    from panrecon_jax.geometry.views import drop_small_segments

    thing = np.array([False, True, False, True])  # 1, 3 things; 2 stuff
    sem = np.full((10, 10), 2)
    ins = np.zeros((10, 10), int)
    sem[:5, :5], ins[:5, :5] = 1, 7  # 25 px: instance 7 of class 1
    sem[9, 9], ins[9, 9] = 1, 8  # 1 px: a speckle of another instance of class 1
    sem[0, 9], ins[0, 9] = 3, 7  # 1 px: the same slot under another class is its own segment
    sem[5:7, 9] = 0  # unlabelled pixels stay so
    s2, i2 = drop_small_segments(sem, ins, thing, 0.02)  # segments under 2 px go
    assert (s2[9, 9], i2[9, 9]) == (0, 0) and (s2[0, 9], i2[0, 9]) == (0, 0)
    assert (s2[:5, :5] == 1).all() and (i2[:5, :5] == 7).all()
    assert (s2[5:7, 9] == 0).all() and (s2[7:9, :] == 2).all()
    # idempotent, and share 0 keeps everything
    again = drop_small_segments(s2, i2, thing, 0.02)
    np.testing.assert_array_equal(again[0], s2)
    np.testing.assert_array_equal(again[1], i2)
    same = drop_small_segments(sem, ins, thing, 0.0)
    np.testing.assert_array_equal(same[0], sem)
    # a stuff class's region is one segment however it is split: 2 px of class 2 in two
    # places survive a 2 px threshold together
    st, st_ins = np.full((10, 10), 3), np.full((10, 10), 5)
    st[0, 0] = st[9, 9] = 2
    st_ins[0, 0] = st_ins[9, 9] = 0
    assert (drop_small_segments(st, st_ins, thing, 0.02)[0] == st).all()
