"""Hole tracing with the sky test (geometry/views.py EmptySpace): sky holes are classified from
a coarse grid of the SDF, without sphere tracing, and surface holes get the same depth."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from panrecon_jax.config import load_config
from panrecon_jax.data import camera
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.field import model
from panrecon_jax.geometry import views

H, W = 24, 32
K = np.array([[16.0, 0, 15.5], [0, 16.0, 11.5], [0, 0, 1]])
GROUND_Z_M = -2.0  # the camera stands 2 m above the ground plane
SCALE_M = 10.0  # metres per normalised unit: the tracing cube is 20 m wide


def looking_along_x() -> np.ndarray:
    """c2w [4, 4]: camera at the world origin, z forward = +x, y down = -z (horizon mid-image)."""
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return c2w


@pytest.fixture(scope="module")
def plane_field():
    """A fresh field whose SDF is the half-space above the ground (field.sdf_init ground_plane)."""
    field_cfg = load_config("configs/smoke.py").field
    params = model.init_field(jax.random.PRNGKey(0), field_cfg,
                              ground_plane=(0.0, 0.0, 1.0, GROUND_Z_M / SCALE_M))
    norm = SceneNorm(np.zeros(3), SCALE_M, np.full(3, -SCALE_M), np.full(3, SCALE_M))
    return params, field_cfg, norm


def sparse_depth(c2w: np.ndarray) -> np.ndarray:
    """float32 [H, W]: LiDAR-like depth on every 5th pixel of the ground, holes elsewhere."""
    dirs = camera.camera_dirs(K, camera.pixel_grid(H, W)) @ c2w[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(dirs[..., 2] < 0, GROUND_Z_M / dirs[..., 2], 0.0)
    sparse = np.zeros((H, W), np.float32)
    sparse.reshape(-1)[::5] = z.reshape(-1)[::5]
    return sparse


def test_sky_holes_are_not_traced_and_ground_holes_keep_their_depth(plane_field, monkeypatch):
    params, field_cfg, norm = plane_field
    c2w = looking_along_x()
    depth = sparse_depth(c2w)
    before = views.fill_depth_holes(params, norm, field_cfg, K, c2w, depth)
    empty = views.empty_space(params, field_cfg, cells=32, block=4, margin=1.5)
    traced = []
    trace = views.trace_rays
    monkeypatch.setattr(views, "trace_rays",
                        lambda *a, **k: traced.append(len(a[2])) or trace(*a, **k))
    after = views.fill_depth_holes(params, norm, field_cfg, K, c2w, depth, empty=empty)

    holes = depth <= 0
    up = np.arange(H)[:, None] < K[1, 2]  # rows above the horizon look at the sky
    up = np.broadcast_to(up, (H, W))
    hit_before = holes & (before > 0)
    assert hit_before[~up].mean() > 0.5 and not hit_before[up].any()  # the old tracer's view
    # the same surface, to tracing tolerance; the sky stays 0 in both
    np.testing.assert_array_equal(after > 0, before > 0)
    np.testing.assert_allclose(after[hit_before], before[hit_before], atol=1e-3)
    np.testing.assert_array_equal(after[~holes], depth[~holes])
    # the sky holes were classified from the grid: only rays below the horizon were traced
    assert len(traced) == 1 and traced[0] <= np.count_nonzero(holes & ~up)
    assert traced[0] >= np.count_nonzero(hit_before)


def test_near_surface_end_bounds_where_rays_meet_the_surface(plane_field):
    params, field_cfg, norm = plane_field
    empty = views.empty_space(params, field_cfg, cells=32, block=4, margin=1.5)
    assert 0.0 < empty.near.mean() < 0.5  # a slab around the plane, not the whole cube
    z_cells = np.flatnonzero(empty.near.any(axis=(0, 1)))  # cells of the slab along z
    plane_cell = (GROUND_Z_M / SCALE_M + 1.0) / empty.cell
    assert z_cells.min() <= plane_cell <= z_cells.max() + 1
    origins = np.zeros((3, 3), np.float32)
    dirs = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, -0.4], [1.0, 0.0, 0.05]], np.float32) / SCALE_M
    far = np.array([10.0, 10.0, 10.0], np.float32)  # metres of t: the cube's faces
    end = views.near_surface_end(empty, origins, dirs, 0.05, far)
    assert end[0] == np.float32(0.05) and end[2] == np.float32(0.05)  # up / above the horizon
    assert end[1] >= -GROUND_Z_M / 0.4  # the downward ray meets the ground at t = 5 m


def test_sky_cells_must_fit_the_block(plane_field):
    params, field_cfg, _ = plane_field
    with pytest.raises(ValueError, match="config.association.sky_cells=30"):
        views.empty_space(params, field_cfg, cells=30, block=4, margin=1.5)


def test_sky_cells_is_validated_with_the_config():
    from panrecon_jax.validate import config_problems

    bad = load_config("configs/smoke.py", {"association.sky_cells": 30})
    assert any("config.association.sky_cells=30: expected 0 (off) or a positive multiple of "
               "config.geometry.block=4" in p for p in config_problems(bad))
    assert not any("sky_cells" in p for p in config_problems(
        load_config("configs/smoke.py", {"association.sky_cells": 32})))
