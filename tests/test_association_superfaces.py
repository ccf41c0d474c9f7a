"""Superfaces (Felzenszwalb on the mesh graph) and the coverage render."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from panrecon_jax.association import superfaces, visibility
from panrecon_jax.data import camera


def _canonical(labels: np.ndarray) -> np.ndarray:
    """Relabel by order of first occurrence, so equal partitions compare equal."""
    _, first, inv = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))
    return rank[inv.reshape(-1)]


def _reference_fh(n, edges, w, k, min_size):
    """The textbook FH loop over all edges (no pre-merge), for comparison."""
    parent = list(range(n))
    size = [1] * n
    thr = [k] * n

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    order = np.argsort(w, kind="stable")
    for e in order:
        a, b = find(edges[e, 0]), find(edges[e, 1])
        if a != b and w[e] <= thr[a] and w[e] <= thr[b]:
            parent[b] = a
            size[a] += size[b]
            thr[a] = w[e] + k / size[a]
    for e in order:
        a, b = find(edges[e, 0]), find(edges[e, 1])
        if a != b and (size[a] < min_size or size[b] < min_size):
            parent[b] = a
            size[a] += size[b]
    return np.array([find(i) for i in range(n)])


def _two_planes(n=12):
    """Floor z=0 (x in [-1, 0]) meeting a wall x=0 (z in [0, 1]) at a 90 degree crease."""
    s = np.linspace(0.0, 1.0, n)
    a, b = np.meshgrid(s, np.linspace(-0.5, 0.5, n), indexing="ij")
    floor = np.stack([a.ravel() - 1.0, b.ravel(), np.zeros(a.size)], 1)
    wall = np.stack([np.zeros(a.size), b.ravel(), a.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    mesh = trimesh.Trimesh(np.concatenate([floor, wall]),
                           np.concatenate([faces, faces[:, ::-1] + n * n]), process=True)
    return mesh


def test_two_planes_at_ninety_degrees_give_two_segments():
    mesh = _two_planes()
    seg = superfaces.segment_mesh(mesh.vertices, mesh.faces, mesh.vertex_normals, k=0.01,
                                  min_size=20)
    assert seg.max() + 1 == 2
    on_floor = (mesh.vertices[:, 2] < 1e-9) & (mesh.vertices[:, 0] < -0.1)
    on_wall = (mesh.vertices[:, 0] > -1e-9) & (mesh.vertices[:, 2] > 0.1)
    assert np.unique(seg[on_floor]).size == 1 and np.unique(seg[on_wall]).size == 1
    assert seg[on_floor][0] != seg[on_wall][0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_premerged_fh_matches_the_textbook_loop(seed):
    rng = np.random.default_rng(seed)
    n = 300
    edges = np.unique(np.sort(rng.integers(0, n, (900, 2)), 1), axis=0)
    edges = edges[edges[:, 0] != edges[:, 1]]
    w = rng.random(edges.shape[0]) ** 3
    w[rng.random(edges.shape[0]) < 0.4] = 0.0  # many exact ties at 0, as on planar meshes
    for k, min_size in ((0.05, 5), (0.5, 1), (0.0, 10)):
        got = superfaces.felzenszwalb_segments(n, edges, w, k=k, min_size=min_size)
        want = _reference_fh(n, edges, w, k, min_size)
        np.testing.assert_array_equal(_canonical(got), _canonical(want))


def test_larger_k_gives_fewer_segments():
    mesh = trimesh.creation.icosphere(subdivisions=3)  # convex: weights (1 - cos)^2 ~ 1e-5
    counts = [superfaces.segment_mesh(mesh.vertices, mesh.faces, mesh.vertex_normals, k=k,
                                      min_size=1).max() + 1 for k in (1e-6, 1e-4, 1e-3, 1.0)]
    assert counts[0] == len(mesh.vertices)  # below every weight: nothing merges
    assert counts[0] > counts[1] > counts[2] > counts[3] == 1


def test_bad_mesh_inputs_are_named():
    with pytest.raises(ValueError, match="faces"):
        superfaces.mesh_edges(np.array([[0, 1, 5]]), 3)
    with pytest.raises(ValueError, match="normals"):
        superfaces.segment_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]),
                                np.full((3, 3), np.nan), k=0.01, min_size=1)


def test_superpoints_are_segment_means():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 4, 0.0]])
    centre, count = superfaces.superpoints(v, np.array([1, 0, 1]))
    np.testing.assert_allclose(centre, [[2, 0, 0], [0, 2, 0]])
    np.testing.assert_array_equal(count, [1, 2])


def test_coverage_render_fills_the_plane_and_nothing_else():
    """A plane 2 m ahead seen through a hole-free depth map: every plane pixel is covered."""
    h, w = 60, 80
    K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])
    c2w = np.eye(4)
    n = 41  # vertex spacing 2.5 cm = 0.75 px at 2 m: sparser than pixels in one direction
    g = np.linspace(-0.5, 0.5, n)
    x, y = np.meshgrid(g, g * 0.6)
    verts = np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.0)], 1)
    idx = np.arange(n * n).reshape(n, n)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    uv = camera.pixel_grid(h, w)
    ray = camera.camera_dirs(K, uv) * 2.0
    on_plane = (np.abs(ray[..., 0]) <= 0.5) & (np.abs(ray[..., 1]) <= 0.3)
    depth = np.where(on_plane, 2.0, 0.0).astype(np.float32)
    label = (verts[:, 0] > 0).astype(np.int64)  # two halves
    edges = superfaces.mesh_edges(faces, verts.shape[0])
    spacing = visibility.vertex_spacing(verts, edges)
    idx_seen, pix, z = visibility.seen_vertices(verts, K, c2w, depth, tol=0.05)
    cov = visibility.coverage_render(label[idx_seen], pix, z, spacing[idx_seen], 60.0, depth,
                                     tol=0.05)
    assert (cov[~on_plane] == -1).all()
    assert (cov[on_plane] >= 0).mean() > 0.99
    right = ray[..., 0] > 0.05
    left = ray[..., 0] < -0.05
    assert (cov[on_plane & right] == 1).mean() > 0.98 and (cov[on_plane & left] == 0).mean() > 0.98


def test_seen_vertices_agree_with_camera_visible():
    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0.3, 31.5], [0, 48.0, 23.5], [0, 0, 1]])
    c2w = np.eye(4)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    c2w[:3, :3] = q * np.sign(np.linalg.det(q))
    c2w[:3, 3] = [0.2, -0.1, -1.5]
    uv = rng.uniform([-10, -10], [74, 58], (5000, 2))  # some outside the 64 x 48 image
    zc = rng.uniform(-0.5, 4.0, 5000)  # some behind the camera
    pts = (camera.camera_dirs(K, uv) * zc[:, None]) @ c2w[:3, :3].T + c2w[:3, 3]
    depth = rng.uniform(0.5, 4.0, (48, 64)).astype(np.float32)
    u, v = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    ok = (zc > 0) & (u >= 0) & (u < 64) & (v >= 0) & (v < 48)
    depth.reshape(-1)[(v * 64 + u)[ok][::2]] = zc[ok][::2]  # half of them on the surface
    depth[:5] = 0.0  # a hole
    want, want_pix = camera.visible(pts, K, c2w, depth, tol=0.05)
    idx, pix, z = visibility.seen_vertices(pts, K, c2w, depth, tol=0.05)
    assert want.sum() > 300
    np.testing.assert_array_equal(idx, np.flatnonzero(want))
    np.testing.assert_array_equal(pix, want_pix[want])
    np.testing.assert_allclose(z, zc[want], rtol=1e-9)
