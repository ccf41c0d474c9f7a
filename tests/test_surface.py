"""Sphere tracing + regula falsi against closed-form ray intersections."""

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.geometry.surface import (bracket_of, march, march_init, regula_falsi,
                                           trace_surface)

RADIUS = 0.5


def sphere(x):
    return jnp.linalg.norm(x, axis=-1) - RADIUS


def _rays(rng, n):
    """Rays from a shell at distance 2..3 with impact parameter away from the tangent."""
    o = rng.normal(size=(n, 3))
    o *= rng.uniform(2, 3, size=(n, 1)) / np.linalg.norm(o, axis=1, keepdims=True)
    target = rng.normal(size=(n, 3))
    target *= rng.uniform(0, 1.0, size=(n, 1)) / np.linalg.norm(target, axis=1, keepdims=True)
    d = target - o
    d *= rng.uniform(0.5, 2.0, size=(n, 1)) / np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def _closed_form(o, d, r):
    a = np.sum(d * d, 1)
    b = np.sum(o * d, 1)
    disc = b * b - a * (np.sum(o * o, 1) - r * r)
    return (-b - np.sqrt(np.maximum(disc, 0))) / a, disc / a


def test_sphere_hits_match_the_closed_form():
    o, d = _rays(np.random.default_rng(0), 256)
    t_ref, disc = _closed_form(o, d, RADIUS)
    # distance of the ray's line from the centre; skip near-tangent rays
    closest = np.sqrt(np.maximum(np.sum(o * o, 1) - np.sum(o * d, 1) ** 2 / np.sum(d * d, 1), 0))
    clear = np.abs(closest - RADIUS) > 0.05
    out = jax.jit(lambda o, d: trace_surface(sphere, o, d, near=0.0, far=10.0))(o, d)
    hit_ref = disc > 0
    assert hit_ref[clear].any() and (~hit_ref[clear]).any()
    np.testing.assert_array_equal(np.asarray(out.hit)[clear], hit_ref[clear])
    both = clear & hit_ref
    np.testing.assert_allclose(np.asarray(out.t)[both], t_ref[both], atol=1e-4)
    r = np.linalg.norm(np.asarray(out.points)[both], axis=1)
    np.testing.assert_allclose(r, RADIUS, atol=1e-4)
    assert np.all(np.asarray(out.t)[~np.asarray(out.hit)] == 10.0)


def test_plane_depth_along_z_one_directions_is_z_depth():
    plane_z = 1.3
    uv = np.random.default_rng(1).uniform(-0.8, 0.8, size=(64, 2))
    dirs = np.concatenate([uv, np.ones((64, 1))], 1)
    origins = np.tile([[0.1, -0.2, -0.5]], (64, 1))
    out = trace_surface(lambda x: x[:, 2] - plane_z, origins, dirs, near=0.05, far=4.0,
                        n_steps=16)
    assert np.asarray(out.hit).all()
    np.testing.assert_allclose(np.asarray(out.t), plane_z + 0.5, atol=1e-4)


def test_rays_starting_inside_find_the_exit_and_near_limits_the_search():
    o = np.zeros((3, 3))
    d = np.array([[1.0, 0, 0], [0, 0, 2.0], [0, -1.0, 0]])
    out = trace_surface(sphere, o, d, near=0.0, far=3.0)
    np.testing.assert_allclose(np.asarray(out.t), [0.5, 0.25, 0.5], atol=1e-4)
    # far before the surface: no hit
    short = trace_surface(sphere, o, d, near=0.0, far=np.array([0.4, 0.2, 0.6]))
    np.testing.assert_array_equal(np.asarray(short.hit), [False, False, True])


def test_refine_reaches_the_sphere_in_a_few_sdf_queries():
    """From the march's brackets (up to 0.16 wide on a sphere of radius 0.5), regula falsi is
    within 1e-4 after 5 SDF queries a ray; bisection would still be 0.16 / 2^5 = 5e-3 off."""
    o, d = _rays(np.random.default_rng(5), 256)
    t_ref, disc = _closed_form(o, d, RADIUS)
    closest = np.sqrt(np.maximum(np.sum(o * o, 1) - np.sum(o * d, 1) ** 2 / np.sum(d * d, 1), 0))
    both = (np.abs(closest - RADIUS) > 0.05) & (disc > 0)
    out = trace_surface(sphere, o, d, near=0.0, far=10.0, n_steps=64, tol=1e-6, max_iter=5)
    assert both.sum() > 50
    np.testing.assert_allclose(np.asarray(out.t)[both], t_ref[both], atol=1e-4)


def test_refine_finds_a_cube_whose_sdf_has_kinks():
    """A cube's max(|x| - h) is not smooth across edges: every hit is still the slab
    method's entry point (rays entering through the top, bottom and sides)."""
    h = 0.4
    rng = np.random.default_rng(6)
    o = rng.uniform(-1.0, 1.0, (400, 3))
    o[:, 2] = rng.choice([-2.0, 2.0], 400)  # above or below the cube
    target = rng.uniform(-0.3, 0.3, (400, 3))  # every ray passes well inside
    d = target - o
    with np.errstate(divide="ignore"):
        lo, hi = (-h - o) / d, (h - o) / d
    enter = np.minimum(lo, hi).max(1)
    leave = np.maximum(lo, hi).min(1)
    out = trace_surface(lambda x: jnp.max(jnp.abs(x) - h, axis=-1), o, d, near=0.0, far=3.0,
                        n_steps=48, tol=1e-6)
    assert np.all(leave - enter > 0.1) and np.asarray(out.hit).all()
    np.testing.assert_allclose(np.asarray(out.t), enter, atol=1e-4)


def test_exact_zeros_at_near_and_at_a_march_step_are_the_hits():
    """A plane 1 - z reached exactly: at near (the first SDF query is 0) and by a march step
    of exactly |sdf| = 1 that lands on it; a NaN-free answer within the bracket either way."""
    plane = lambda x: 1.0 - x[:, 2]  # noqa: E731
    d = np.tile([[0.0, 0.0, 1.0]], (2, 1))
    o = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.0]])
    out = trace_surface(plane, o, d, near=0.0, far=4.0, n_steps=16)
    assert np.asarray(out.hit).all()
    np.testing.assert_array_equal(np.asarray(out.t), [0.0, 1.0])


def test_jitted_trace_compiles_once_for_new_ray_values():
    traces = []

    def sdf(x):
        traces.append(1)
        return sphere(x)

    f = jax.jit(lambda o, d: trace_surface(sdf, o, d, near=0.0, far=5.0))
    rng = np.random.default_rng(2)
    f(*_rays(rng, 32))
    n = len(traces)
    f(*_rays(rng, 32))
    assert n > 0 and len(traces) == n


def test_regula_falsi_in_rounds_on_the_rays_not_done_equals_one_loop():
    """Rounds of one iteration, each on the rays still not done (views.trace_rays refines
    so), give every ray the t and the state one loop over all rays gives it."""
    o, d = _rays(np.random.default_rng(6), 200)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    far = jnp.full(len(o), 10.0)
    state = march(sphere, o, d, march_init(sphere, o, d, jnp.zeros(len(o))), far,
                  jnp.full(len(o), 0.15), n_steps=80)
    whole = regula_falsi(sphere, o, d, bracket_of(state, far), tol=1e-7, max_iter=40)
    br = jax.tree.map(np.array, bracket_of(state, far))
    left = []
    for _ in range(40):
        active = np.flatnonzero(~br.done)
        left.append(len(active))
        if not len(active):
            break
        sub = regula_falsi(sphere, o[active], d[active],
                           jax.tree.map(lambda a: a[active], br), tol=1e-7, max_iter=1)
        for name in ("a", "fa", "b", "fb", "t", "done"):
            getattr(br, name)[active] = np.asarray(getattr(sub, name))
    assert left[0] > 100 and len(set(left)) > 3  # rays converge after different counts
    for name in ("a", "fa", "b", "fb", "t", "done"):
        np.testing.assert_array_equal(getattr(br, name), np.asarray(getattr(whole, name)))


def test_compacted_rounds_trace_the_same_surface_as_one_march():
    """views.trace_rays (rounds on the still-marching rays only) == trace_surface on a field."""
    from pathlib import Path

    from panrecon_jax.config import load_config
    from panrecon_jax.field import model
    from panrecon_jax.geometry.views import trace_rays

    cfg = load_config(str(Path(__file__).resolve().parents[1] / "configs" / "smoke.py"))
    spec = model.FieldSpec.from_config(cfg.field)
    params = model.init_field(jax.random.PRNGKey(0), spec)  # inside-out sphere of radius 0.5
    rng = np.random.default_rng(4)
    n = 300  # not a multiple of the chunk: padding is exercised
    o = rng.uniform(-0.2, 0.2, size=(n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    far = np.full(n, 1.5, np.float32)
    far[:20] = 0.1  # some rays end before the surface: they must miss
    ref = jax.jit(lambda o, d: trace_surface(lambda x: model.sdf(params, x, spec), o, d,
                                             near=0.0, far=far, n_steps=30))(o, d)
    out = trace_rays(params, spec, o, d, 0.0, far, n_steps=30, round_steps=7, chunk=128)
    np.testing.assert_array_equal(out.hit, np.asarray(ref.hit))
    assert out.hit[20:].mean() > 0.9 and not out.hit[:20].any()
    np.testing.assert_allclose(out.t, np.asarray(ref.t), atol=1e-4)
    r = np.linalg.norm(out.points[out.hit], axis=1)
    np.testing.assert_allclose(r, 0.5, atol=0.05)  # the init is a sphere up to grid noise


def test_renders_refined_in_rounds_equal_one_refinement_of_every_ray(monkeypatch):
    """views.trace_rays with rounds of REFINE_ROUND gives the very t of one round of them
    all (REFINE_ROUND = REFINE_MAX_ITER: the refinement before rounds)."""
    from pathlib import Path

    from panrecon_jax.config import load_config
    from panrecon_jax.field import model
    from panrecon_jax.geometry import views

    cfg = load_config(str(Path(__file__).resolve().parents[1] / "configs" / "smoke.py"))
    spec = model.FieldSpec.from_config(cfg.field)
    params = model.init_field(jax.random.PRNGKey(1), spec)
    rng = np.random.default_rng(7)
    o = rng.uniform(-0.2, 0.2, size=(700, 3)).astype(np.float32)
    d = rng.normal(size=(700, 3)).astype(np.float32)
    far = np.full(700, 1.5, np.float32)

    def trace(round_iters):
        monkeypatch.setattr(views, "REFINE_ROUND", round_iters)
        views._trace_fns.cache_clear()  # its refinement round closes over REFINE_ROUND
        return views.trace_rays(params, spec, o, d, 0.0, far, n_steps=30, chunk=128,
                                tol=1e-6)

    rounds, whole = trace(4), trace(views.REFINE_MAX_ITER)
    views._trace_fns.cache_clear()
    assert rounds.hit.mean() > 0.9
    np.testing.assert_array_equal(rounds.hit, whole.hit)
    np.testing.assert_array_equal(rounds.t, whole.t)


def test_depth_holes_are_traced_on_the_field_and_only_the_holes():
    """A field that is exactly the floor z = 0 (the plane init): traced holes get the floor's
    z-depth, pixels looking at the sky stay holes, measured pixels are kept as they are."""
    import dataclasses

    from panrecon_jax.config import load_config
    from panrecon_jax.data.scene import SceneNorm
    from panrecon_jax.field import model
    from panrecon_jax.geometry.views import fill_depth_holes
    from tests.conftest import REPO

    cfg = load_config(str(REPO / "configs" / "smoke.py"))
    spec = dataclasses.replace(model.FieldSpec.from_config(cfg.field), sdf_hidden=128)
    norm = SceneNorm(np.zeros(3), 10.0, -np.full(3, 10.0), np.full(3, 10.0))
    params = model.init_field(jax.random.PRNGKey(0), spec, ground_plane=(0.0, 0.0, 1.0, 0.0))
    h, w, f = 24, 32, 30.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    a = np.radians(10.0)  # level camera along +x, pitched 10 degrees down, 1.5 m up
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch = np.array([[1.0, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = level @ pitch, (0.0, 0.0, 1.5)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    dirs = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1) @ c2w[:3, :3].T
    floor = np.where(dirs[..., 2] < 0, 1.5 / np.maximum(-dirs[..., 2], 1e-9), 0.0)  # z-depth
    floor = np.where(floor < 9.0, floor, 0.0)  # the box is 10 m: farther floor is outside
    measured = np.where((u + v) % 3 == 0, 7.0, 0.0).astype(np.float32)  # every 3rd pixel
    filled = fill_depth_holes(params, norm, spec, K, c2w, measured)
    kept = measured > 0
    np.testing.assert_array_equal(filled[kept], measured[kept])
    near_floor = ~kept & (floor > 0)
    assert near_floor.sum() > 50 and (~kept & (dirs[..., 2] > 0)).sum() > 20
    # the init carries 1e-4 weight noise (~1 cm of SDF), stretched along grazing rays
    np.testing.assert_allclose(filled[near_floor], floor[near_floor], rtol=5e-3)
    assert np.all(filled[~kept & (dirs[..., 2] > 0)] == 0)  # the sky stays a hole


def _ground_plane_view(background: str):
    """(spec, norm, params, K, c2w, h, w): a field initialised as the ground z = 0 m and a
    12 x 16 camera 1.5 m above it, level, looking along +x."""
    import dataclasses

    from panrecon_jax.config import load_config
    from panrecon_jax.data.scene import SceneNorm
    from panrecon_jax.field import model
    from tests.conftest import REPO

    cfg = load_config(str(REPO / "configs" / "smoke.py"))
    spec = dataclasses.replace(model.FieldSpec.from_config(cfg.field), sdf_hidden=128,
                               background=background)
    norm = SceneNorm(np.zeros(3), 10.0, -np.full(3, 10.0), np.full(3, 10.0))
    params = model.init_field(jax.random.PRNGKey(1), spec, ground_plane=(0.0, 0.0, 1.0, 0.0))
    h, w, f = 12, 16, 15.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # level, along +x
    c2w[2, 3] = 1.5
    return spec, norm, params, K, c2w, h, w


def test_surface_renders_paint_the_sky_where_rays_miss():
    from panrecon_jax.field import model
    from panrecon_jax.geometry.views import surface_render_fn

    spec, norm, params, K, c2w, h, w = _ground_plane_view("sky")
    f = K[0, 0]
    out = surface_render_fn(params, norm, spec, np.zeros(1, bool), chunk=64)(K, c2w, h, w)
    miss = out["depth"] == 0
    assert miss[: h // 2].all() and (~miss[-2:]).all()  # sky above the horizon, floor below
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    dirs = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1) @ c2w[:3, :3].T
    sky = np.asarray(model.sky_color(params, jnp.asarray(dirs[miss], jnp.float32), spec))
    np.testing.assert_allclose(out["rgb"][miss], sky, atol=1e-6)


def test_surface_renders_take_point_labels_where_they_have_a_class():
    """export.render_labels = association: labels of the hit points (world metres) replace
    the heads' wherever their class is not 0; elsewhere the render is the heads' own."""
    from panrecon_jax.field import model
    from panrecon_jax.geometry.views import surface_render_fn

    spec, norm, params, K, c2w, h, w = _ground_plane_view("none")
    params = model.add_label_branches(jax.random.PRNGKey(2), params, spec, num_classes=2)
    thing = np.array([False, False, True])  # 1 stuff, 2 thing
    asked = []

    def point_labels(world):  # class 2, instance 7 beyond x = 8 m; no class nearer
        asked.append(world)
        far = world[:, 0] > 8.0
        return np.where(far, 2, 0), np.where(far, 7, 0)

    plain = surface_render_fn(params, norm, spec, thing, chunk=64)(K, c2w, h, w)
    out = surface_render_fn(params, norm, spec, thing, chunk=64,
                            point_labels=point_labels)(K, c2w, h, w)
    hit = out["depth"] > 0
    far = hit & (out["depth"] > 8.0)  # the camera at x = 0 looks along +x: depth = x
    assert far.any() and (hit & ~far).any()
    assert (out["semantic"][far] == 2).all() and (out["instance"][far] == 7).all()
    assert not (plain["instance"][far] == 7).all()  # the heads alone say otherwise
    np.testing.assert_array_equal(out["semantic"][~far], plain["semantic"][~far])
    np.testing.assert_array_equal(out["instance"][~far], plain["instance"][~far])
    np.testing.assert_allclose(np.concatenate(asked)[:, 2], 0.0, atol=0.02)  # ground hits


def test_a_mesh_guided_trace_finds_the_same_surface_from_just_in_front_of_it():
    """TraceGuide starts each ray margin_m before the mesh's raster depth: with the field's
    own surface as the mesh the hits and depths are the unguided ones; a mesh behind that
    surface would start the march past it (so the start is really used)."""
    from panrecon_jax.geometry.views import TraceGuide, surface_render_fn

    spec, norm, params, K, c2w, h, w = _ground_plane_view("none")

    def quad(z):  # a 40 x 80 m rectangle ahead of the camera at height z m, two triangles
        v = np.array([[1, -40, z], [41, -40, z], [41, 40, z], [1, 40, z]], float)
        return v, np.array([[0, 1, 2], [0, 2, 3]])

    render = lambda guide: surface_render_fn(params, norm, spec, np.zeros(1, bool), chunk=64,
                                             guide=guide)(K, c2w, h, w)
    plain = render(None)
    floor = plain["depth"] > 0
    assert floor[-2:].all() and not floor[: h // 2].any()
    guided = render(TraceGuide(*quad(0.0), margin_m=0.1, step_m=0.05))
    np.testing.assert_array_equal(guided["depth"] > 0, floor)
    np.testing.assert_allclose(guided["depth"], plain["depth"], atol=2e-3)
    start = TraceGuide(*quad(0.0), margin_m=0.1, step_m=0.05).start_m(K, c2w, h, w, 0.05)
    start = start.reshape(h, w)
    assert np.all(start[floor] > 0.05) and np.all(start[floor] < plain["depth"][floor])
    past = render(TraceGuide(*quad(-1.0), margin_m=0.1, step_m=0.05))  # starts below the floor
    assert np.abs(past["depth"] - plain["depth"])[floor].max() > 0.1


def test_a_guided_march_does_not_step_over_a_thing_thinner_than_its_step():
    """A 10 cm sphere 0.85 m ahead, seen by a march of 8 steps (each >= 23 cm, as a street's
    100 m rays at 96 steps take >= 1 m): from the guide's start 6 cm in front of it the
    first step lands behind it unless the guide's fine step (half a mesh voxel) holds."""
    import dataclasses

    import trimesh

    from panrecon_jax.config import load_config
    from panrecon_jax.data.scene import SceneNorm
    from panrecon_jax.field import model
    from panrecon_jax.geometry.views import TraceGuide, surface_render_fn
    from tests.conftest import REPO

    cfg = load_config(str(REPO / "configs" / "smoke.py"))
    spec = dataclasses.replace(model.FieldSpec.from_config(cfg.field), sdf_hidden=128,
                               background="none", sphere_init_radius=0.05)
    norm = SceneNorm(np.zeros(3), 1.0, -np.ones(3), np.ones(3))
    params = model.init_field(jax.random.PRNGKey(0), spec)
    h = w = 5
    K = np.array([[400.0, 0, 2], [0, 400.0, 2], [0, 0, 1]])  # rays within 5 mm of the axis
    c2w = np.eye(4)
    c2w[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # along +x
    c2w[0, 3] = -0.9
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.05)

    def depth(n_steps, guide=None):
        return surface_render_fn(params, norm, spec, np.zeros(1, bool), n_steps=n_steps,
                                 chunk=32, guide=guide)(K, c2w, h, w)["depth"]

    truth = depth(256)  # unguided, 7 mm steps
    assert np.all(np.abs(truth - 0.85) < 0.01)
    coarse = TraceGuide(ball.vertices, ball.faces, margin_m=0.06, step_m=np.inf)
    assert np.all(np.abs(depth(8, coarse) - 0.85) > 0.05)  # stepped over: no sphere there
    fine = TraceGuide(ball.vertices, ball.faces, margin_m=0.06, step_m=0.01)
    np.testing.assert_allclose(depth(8, fine), truth, atol=1e-3)
    # a face nearer than near + margin: the start is near itself, and the ray is still
    # guided (its fine step holds), unlike a pixel without a face
    close = TraceGuide(ball.vertices, ball.faces, margin_m=0.85, step_m=0.01)
    np.testing.assert_allclose(close.start_m(K, c2w, h, w, 0.05), 0.05)
    np.testing.assert_allclose(depth(8, close), truth, atol=1e-3)
    away = c2w.copy()
    away[:3, :3] = c2w[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # looking along -x: no face
    assert not close.start_m(K, away, h, w, 0.05).any()
