"""visibility.mesh_depth: the stage-1 mesh's vertex z-buffer that fills depth holes."""

import numpy as np
import pytest

from panrecon_jax.association import visibility
from panrecon_jax.config import load_config
from panrecon_jax.validate import config_problems

H, W = 12, 16
K = np.array([[10.0, 0.0, 8.0], [0.0, 10.0, 6.0], [0.0, 0.0, 1.0]])
C2W = np.eye(4)  # camera at the origin looking down +z (docs/conventions.md)


def _brute_force(vertices: np.ndarray) -> np.ndarray:
    """Per pixel, the least z of the vertices whose rounded projection lands on it."""
    out = np.zeros((H, W))
    for y in range(H):
        for x in range(W):
            best = np.inf
            for p in vertices:
                if p[2] <= 1e-6:
                    continue
                u = int(np.floor(K[0, 0] * p[0] / p[2] + K[0, 2] + 0.5))
                v = int(np.floor(K[1, 1] * p[1] / p[2] + K[1, 2] + 0.5))
                if (u, v) == (x, y):
                    best = min(best, p[2])
            out[y, x] = best if np.isfinite(best) else 0.0
    return out


def test_zbuffer_equals_brute_force_min():
    rng = np.random.default_rng(0)
    v = np.column_stack([rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), rng.uniform(-1, 6, 300)])
    got = visibility.mesh_depth(v, np.full(300, 0.1), K, C2W, (H, W), splat=False)
    np.testing.assert_allclose(got, _brute_force(v), atol=1e-5)
    assert (got > 0).any() and (got == 0).any()


def test_vertex_behind_another_is_occluded_and_sky_stays_zero():
    # two vertices on the optical axis (pixel (8, 6)): the far one is hidden
    v = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 2.0]])
    for splat in (False, True):
        d = visibility.mesh_depth(v, np.full(2, 0.05), K, C2W, (H, W), splat=splat)
        assert d[6, 8] == pytest.approx(2.0)
        covered = d > 0
        # sky: no vertex projects or splats there (radius 0.75 * 10 * 0.05 / 2 + 1 ~ 1.2 px)
        assert covered.sum() == (1 if not splat else 5)
        assert (d[~covered] == 0).all()


def test_splat_fills_gaps_and_a_sparse_occluder_wins():
    # a far wall dense in the image, a near sparse plate (spacing 0.4 m) in front of its middle
    ys, xs = np.mgrid[-6:7, -8:9].astype(np.float64)
    wall = np.column_stack([xs.ravel() * 1.0, ys.ravel() * 1.0, np.full(xs.size, 10.0)])
    py, px = np.mgrid[-1:2, -1:2].astype(np.float64)
    plate = np.column_stack([px.ravel() * 0.4, py.ravel() * 0.4, np.full(px.size, 2.0)])
    v = np.vstack([wall, plate])
    spacing = np.r_[np.full(len(wall), 1.0), np.full(len(plate), 0.4)]
    d = visibility.mesh_depth(v, spacing, K, C2W, (H, W), splat=True)
    nosplat = visibility.mesh_depth(v, spacing, K, C2W, (H, W), splat=False)
    # the plate's vertices land 2 px apart: wall vertices land in the gaps between them
    assert nosplat[6, 9] == pytest.approx(10.0)
    assert d[6, 9] == pytest.approx(2.0)  # the plate's splats hide the wall there
    assert (d > 0).all()  # the wall's splats (1 px apart) leave no gap
    assert d[0, 0] == pytest.approx(10.0)


def test_hole_depth_is_validated():
    config = load_config("configs/smoke.py")
    assert not [p for p in config_problems(config) if "hole_depth" in p]
    config.association.hole_depth = "raster"
    problems = [p for p in config_problems(config) if "hole_depth" in p]
    assert problems and "field" in problems[0]
