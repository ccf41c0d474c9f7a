"""Grid evaluation, marching cubes, clean-up, PLY round trip and JAX camera math."""

import numpy as np
import jax.numpy as jnp
import pytest

from panrecon_jax.data import camera as np_camera
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.geometry import camera as jcam
from panrecon_jax.geometry import grid as gg
from panrecon_jax.geometry import mesh as gm

# world box [-1, 3] x [0, 4] x [1, 5] m, normalised [-1, 1]^3, 2 m per unit
NORM = SceneNorm(np.array([1.0, 2.0, 3.0]), 2.0, np.array([-1.0, 0.0, 1.0]),
                 np.array([3.0, 4.0, 5.0]))


def sphere(x):
    return jnp.linalg.norm(x, axis=-1) - 0.5


def box_and_sphere(x):
    q = jnp.abs(x - jnp.array([[0.3, -0.2, 0.1]])) - jnp.array([[0.3, 0.2, 0.25]])
    box = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(q.max(-1), 0.0)
    ball = jnp.linalg.norm(x + jnp.array([[0.4, 0.3, 0.2]]), axis=-1) - 0.35
    return jnp.minimum(box, ball)


def test_sphere_mesh_has_radius_within_a_voxel_and_outward_normals():
    mesh = gm.extract_mesh(sphere, NORM, resolution=48, chunk=4096, min_fragment_frac=0.01)
    voxel_m = gg.grid_spec(NORM, resolution=48).voxel * NORM.scale
    radial = mesh.vertices - NORM.center
    r = np.linalg.norm(radial, axis=1)
    assert np.abs(r - 1.0).max() < voxel_m  # radius 0.5 normalised = 1 m
    np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, atol=1e-5)
    assert np.min(np.sum(mesh.vertex_normals * radial / r[:, None], axis=1)) > 0.99
    assert mesh.is_watertight and mesh.volume > 0  # faces wound outward too
    assert mesh.volume == pytest.approx(4 / 3 * np.pi, rel=0.02)


def test_coarse_to_fine_grid_equals_dense_near_the_surface():
    spec = gg.grid_spec(NORM, resolution=81, block=8)
    assert spec.shape == (81, 81, 81)
    c2f = gg.evaluate_grid(box_and_sphere, spec, chunk=8192, margin=1.0)
    dense = gg.evaluate_grid(box_and_sphere, spec, chunk=8192, coarse_to_fine=False)
    assert c2f.num_queries < 0.5 * dense.num_queries
    np.testing.assert_allclose(c2f.values[c2f.fine], dense.values[c2f.fine], atol=1e-6)
    d = dense.values
    corners = np.stack([d[i:i + 80, j:j + 80, k:k + 80]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    surface_cells = (corners.min(0) <= 0) & (corners.max(0) >= 0)
    assert surface_cells.any() and c2f.cells[:-1, :-1, :-1][surface_cells].all()
    np.testing.assert_array_equal(np.sign(c2f.values), np.sign(d))  # far values keep the sign


def test_refinement_grows_along_a_surface_the_coarse_pass_underrates():
    def steep(x):  # 30x the distance: the coarse test alone would refine almost nothing
        return 30.0 * sphere(x)

    spec = gg.grid_spec(NORM, resolution=65, block=8)
    c2f = gg.evaluate_grid(steep, spec, chunk=8192, margin=1.0)
    seed_only = gg.evaluate_grid(steep, spec, chunk=8192, margin=1.0, max_grow=0)
    assert seed_only.cells.sum() < 0.5 * c2f.cells.sum()
    kw = dict(chunk=8192, min_fragment_frac=0.0)
    a = gm.mesh_from_grid(c2f, steep, NORM, **kw)
    b = gm.mesh_from_grid(gg.evaluate_grid(steep, spec, chunk=8192, coarse_to_fine=False),
                          steep, NORM, **kw)
    assert a.is_watertight and len(a.faces) == len(b.faces)
    np.testing.assert_allclose(np.sort(a.vertices, axis=0), np.sort(b.vertices, axis=0), atol=1e-6)


def test_two_extractions_trace_the_sdf_once_each_way():
    traces = []

    def sdf(params, x):
        traces.append(x.shape)
        return jnp.linalg.norm(x, axis=-1) - params["radius"]

    kw = dict(chunk=4096, min_fragment_frac=0.0)
    m1 = gm.extract_mesh(sdf, NORM, resolution=32, params={"radius": jnp.float32(0.5)}, **kw)
    n_first = len(traces)
    m2 = gm.extract_mesh(sdf, NORM, resolution=40, params={"radius": jnp.float32(0.3)}, **kw)
    assert n_first == 2  # grid query + normal (gradient) query
    assert len(traces) == n_first  # new resolution and parameters: no retrace
    assert np.linalg.norm(m1.vertices - NORM.center, axis=1).mean() == pytest.approx(1.0, abs=0.02)
    assert np.linalg.norm(m2.vertices - NORM.center, axis=1).mean() == pytest.approx(0.6, abs=0.02)


def test_fragment_removal_drops_a_small_far_blob():
    blob_c = jnp.array([[0.75, 0.75, 0.75]])

    def sdf(x):
        return jnp.minimum(sphere(x), jnp.linalg.norm(x - blob_c, axis=-1) - 0.05)

    kept = gm.extract_mesh(sdf, NORM, resolution=64, chunk=8192, min_fragment_frac=0.02)
    raw = gm.extract_mesh(sdf, NORM, resolution=64, chunk=8192, min_fragment_frac=0.0)
    far = lambda m: np.linalg.norm(NORM.to_normalized(m.vertices), axis=1) > 0.7  # noqa: E731
    assert far(raw).sum() > 0 and far(kept).sum() == 0
    assert len(kept.faces) > 0.95 * len(raw.faces)
    assert kept.is_watertight and len(kept.vertices) == len(np.unique(kept.faces))


def test_extract_mesh_without_zero_crossing_raises():
    with pytest.raises(ValueError, match="no zero crossing"):
        gm.extract_mesh(lambda x: jnp.linalg.norm(x, axis=-1) + 1.0, NORM, resolution=16,
                        chunk=1024, min_fragment_frac=0.0)


def test_ply_round_trip_keeps_vertex_properties(tmp_path):
    mesh = gm.extract_mesh(sphere, NORM, resolution=16, chunk=1024, min_fragment_frac=0.0)
    v = len(mesh.vertices)
    attrs = dict(semantic=np.arange(v, dtype=np.uint16) % 7,
                 instance=np.arange(v, dtype=np.int32) * 3,
                 confidence=np.linspace(0, 1, v).astype(np.float32))
    path = tmp_path / "mesh.ply"
    gm.save_mesh_ply(mesh, path, attrs)
    assert [p.name for p in tmp_path.iterdir()] == ["mesh.ply"]  # no temporary left behind
    back = gm.load_mesh_ply(path)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-5)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.vertex_normals, mesh.vertex_normals, atol=1e-6)
    for k, a in attrs.items():
        np.testing.assert_array_equal(back.vertex_attributes[k], a)
        assert back.vertex_attributes[k].dtype == a.dtype
    with pytest.raises(ValueError, match="semantic.*must be int or float"):
        gm.save_mesh_ply(mesh, path, dict(semantic=np.zeros(v + 1, int)))
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        gm.load_mesh_ply(tmp_path / "missing.ply")


def test_jax_camera_matches_numpy_camera():
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0.5, 160.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]])
    a = rng.normal(size=3)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R, a
    pts = a + rng.normal(size=(200, 3)) * 2
    uv_np, z_np = np_camera.project(pts, K, c2w)
    uv_j, z_j = jcam.project(jnp.asarray(pts, jnp.float32), jnp.asarray(K, jnp.float32),
                             jnp.asarray(c2w, jnp.float32))
    front = z_np > 0.2
    np.testing.assert_allclose(np.asarray(uv_j)[front], uv_np[front], rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(np.asarray(z_j), z_np, atol=1e-5)
    uv = rng.uniform(0, 300, size=(50, 2))
    o, d = jcam.pixel_rays(jnp.asarray(K), jnp.asarray(c2w), jnp.asarray(uv))
    world = np_camera.camera_dirs(K, uv) @ R.T
    np.testing.assert_allclose(np.asarray(d), world, atol=1e-5)
    depth = np.where(rng.uniform(size=(240, 320)) < 0.9, 3.0, 0.0).astype(np.float32)
    seen_np, _ = np_camera.visible(pts, K, c2w, depth, tol=1.0)
    seen_j = jcam.depth_test(jnp.asarray(pts, jnp.float32), jnp.asarray(K, jnp.float32),
                             jnp.asarray(c2w, jnp.float32), jnp.asarray(depth), tol=1.0)
    assert seen_np.any() and (np.asarray(seen_j) == seen_np).mean() > 0.99
