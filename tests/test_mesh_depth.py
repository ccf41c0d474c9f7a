"""visibility.mesh_depth: the z-buffer raster of the stage-1 mesh that fills depth holes."""

import numpy as np
import pytest

from panrecon_jax.association import visibility
from panrecon_jax.config import load_config
from panrecon_jax.validate import config_problems

H, W = 12, 16
K = np.array([[10.0, 0.0, 8.0], [0.0, 10.0, 6.0], [0.0, 0.0, 1.0]])
C2W = np.eye(4)  # camera at the origin looking down +z (docs/conventions.md)


def _brute_force(vertices: np.ndarray, faces: np.ndarray, near_m: float) -> np.ndarray:
    """Per pixel centre, the least z where its ray meets a face (Moller-Trumbore, in 3D)."""
    out = np.zeros((H, W))
    kinv = np.linalg.inv(K)
    for y in range(H):
        for x in range(W):
            d = kinv @ np.array([x, y, 1.0])  # z = 1: the hit's t is its z-depth
            best = np.inf
            for f in faces:
                a, b, c = vertices[f]
                if min(a[2], b[2], c[2]) <= near_m:
                    continue
                e1, e2 = b - a, c - a
                p = np.cross(d, e2)
                det = e1 @ p
                if abs(det) < 1e-12:
                    continue
                s = -a
                u = (s @ p) / det
                q = np.cross(s, e1)
                v = (d @ q) / det
                if u >= 0 and v >= 0 and u + v <= 1:
                    best = min(best, (e2 @ q) / det)
            out[y, x] = best if np.isfinite(best) else 0.0
    return out


def test_raster_equals_brute_force_ray_casting():
    rng = np.random.default_rng(0)
    n = 30
    v = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(-0.5, 6, n)])
    faces = rng.integers(0, n, (8, 3))
    got = visibility.mesh_depth(v, faces, K, C2W, (H, W), chunk=37)  # several chunks
    want = _brute_force(v, faces, 0.05)
    # a pixel centre exactly on an edge may fall either way: allow a handful of them
    differ = ~np.isclose(got, want, atol=1e-4)
    assert differ.sum() <= 2, (got, want)
    assert (got > 0).sum() > 20 and (got == 0).any()


def test_faces_culled_before_the_raster_are_those_that_cover_no_pixel_centre():
    # the culling decides on per-vertex integers: a face larger than the image with every
    # vertex outside it, tiny faces around or between pixel centres, faces beside and behind
    # the camera must all come out as the brute-force ray cast has them
    rng = np.random.default_rng(1)
    big = np.array([[-40.0, -30.0, 4.0], [40.0, -30.0, 4.5], [0.0, 40.0, 5.0]])
    at = np.array([13.0, 9.0]) - K[:2, 2]  # pixel centre (13, 9), 2 m out: (1.0, 0.6) m
    tiny_on = np.column_stack([np.array([[-0.01, -0.01], [0.02, -0.01], [0.0, 0.02]])
                               + at / K[0, 0] * 2.0, np.full(3, 2.0)])  # a tenth of a pixel
    tiny_off = tiny_on + np.array([0.1, 0.1, 0.0])  # half a pixel over: between the centres
    beside = big + np.array([200.0, 0.0, 0.0])
    behind = big * np.array([1.0, 1.0, -1.0])
    n = 60  # small random faces in front, some far and smaller than a pixel
    pts = np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), rng.uniform(1, 30, n)])
    small = (pts[:, None] + rng.normal(0, 0.05, (n, 3, 3))).reshape(-1, 3)
    v = np.vstack([big, tiny_on, tiny_off, beside, behind, small])
    faces = np.arange(len(v)).reshape(-1, 3)
    got = visibility.mesh_depth(v, faces, K, C2W, (H, W))
    want = _brute_force(v, faces, 0.05)
    assert (~np.isclose(got, want, atol=1e-4)).sum() <= 2
    assert got[9, 13] == pytest.approx(2.0, abs=1e-3)  # the tiny face holds that centre
    assert got[10, 14] != pytest.approx(2.0, abs=1e-3)  # the one beside it holds none
    assert (got > 0).all()  # the big face covers every pixel centre


def test_the_culled_raster_equals_the_raster_of_every_face_bit_for_bit(monkeypatch):
    # vertices on exact pixel centres and edges (u = -1, 0, W - 1, W; v likewise), some
    # behind the camera or inside the near plane: culling may only drop faces that cover no
    # pixel centre, so the depth must not change by a single bit
    rng = np.random.default_rng(3)
    n = 400
    z = rng.choice([-1.0, 0.01, 0.5, 1.0, 2.0, 3.5, 8.0], n)
    u = rng.choice([-1.0, 0.0, 0.5, 3.0, W - 1.0, W - 0.5, W, W + 3.0], n)
    vv = rng.choice([-1.0, 0.0, 0.5, 2.0, H - 1.0, H - 0.5, H, H + 2.0], n)
    pts = np.column_stack([(u - K[0, 2]) / K[0, 0] * np.abs(z), (vv - K[1, 2]) / K[1, 1]
                           * np.abs(z), z])
    faces = rng.integers(0, n, (300, 3))
    culled = visibility.mesh_depth(pts, faces, K, C2W, (H, W))

    def near_plane_only(f, u, v, z, shape, near_m):
        return f[(z[f] > near_m).all(1)].astype(np.int64)

    monkeypatch.setattr(visibility, "_faces_in_view", near_plane_only)
    every_face = visibility.mesh_depth(pts, faces, K, C2W, (H, W))
    np.testing.assert_array_equal(culled, every_face)
    assert (culled > 0).sum() > 20


def test_a_face_behind_another_is_occluded_and_sky_stays_zero():
    # a small near triangle in front of a large far one; the image corners see neither
    far = np.array([[-3.0, -2.0, 5.0], [3.0, -2.0, 5.0], [0.0, 2.0, 5.0]])
    near = np.array([[-0.2, -0.2, 2.0], [0.2, -0.2, 2.0], [0.0, 0.2, 2.0]])
    v = np.vstack([far, near])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    for order in (faces, faces[::-1]):
        d = visibility.mesh_depth(v, order, K, C2W, (H, W))
        assert d[6, 8] == pytest.approx(2.0)  # the optical axis meets both: the near one wins
        assert d[6, 6] == pytest.approx(5.0)  # outside the near triangle: the far one
        assert d[0, 0] == 0 and d[11, 15] == 0  # sky: no face there
        assert set(np.unique(d).round(4)) == {0.0, 2.0, 5.0}  # both faces are flat in z


def test_slanted_face_has_perspective_correct_depth():
    # a plane z = 3 + 0.5 y: each pixel's depth is where its ray meets that plane
    v = np.array([[-3.0, -2.0, 2.0], [3.0, -2.0, 2.0], [0.0, 2.0, 4.0]])
    d = visibility.mesh_depth(v, np.array([[0, 1, 2]]), K, C2W, (H, W))
    ys, xs = np.nonzero(d > 0)
    ray_y = (ys - K[1, 2]) / K[1, 1]  # y = ray_y * z on the ray
    np.testing.assert_allclose(d[ys, xs], 3.0 / (1.0 - 0.5 * ray_y), rtol=1e-5)
    assert ys.size > 10


def test_hole_depth_is_validated():
    config = load_config("configs/smoke.py")
    assert not [p for p in config_problems(config) if "hole_depth" in p]
    config.association.hole_depth = "raster"
    problems = [p for p in config_problems(config) if "hole_depth" in p]
    assert problems and "field" in problems[0]


def test_association_quality_fills_sparse_depth_as_the_pipeline_does():
    """experiments/association_quality.py scores the association with the pipeline's hole
    depth (the mesh raster), so a LiDAR street is not scored with most pixels uncovered."""
    import types

    import trimesh

    from tests.conftest import load_experiment

    aq = load_experiment("association_quality")
    config = load_config("configs/smoke.py")
    mesh = trimesh.Trimesh([[-5, -5, 4.0], [5, -5, 4.0], [0, 5, 4.0]], [[0, 1, 2]])
    scene = types.SimpleNamespace(K=K[None], c2w=C2W[None], height=H, width=W, num_frames=1)
    dense = np.full((1, H, W), 4.0, np.float32)
    assert aq.hole_depth(config, scene, dense, mesh) is None  # no holes: nothing to fill
    sparse = dense.copy()
    sparse[:, ::2] = 0.0
    filled = aq.hole_depth(config, scene, sparse, mesh)
    expect = visibility.mesh_depth(visibility.columns(mesh.vertices), np.asarray(mesh.faces),
                                   K, C2W, (H, W))
    assert filled.shape == (1, H, W) and (expect > 0).mean() > 0.5
    np.testing.assert_allclose(filled[0], expect, atol=1e-5)
    config.association.hole_depth = "field"
    with pytest.raises(ValueError, match="hole_depth=mesh"):
        aq.hole_depth(config, scene, sparse, mesh)
