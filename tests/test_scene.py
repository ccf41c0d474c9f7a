"""Scene container: validation, lazy frames, bounds and normalisation."""


import numpy as np
import pytest

from panrecon_jax.data import camera
from panrecon_jax.data.scene import LazyFrames, Scene, SceneNorm


def _frames(n=3, h=8, w=10, depth=1.0):
    rgb = np.zeros((n, h, w, 3), np.uint8)
    d = np.full((n, h, w), depth, np.float32)
    K = np.array([[10.0, 0, 5], [0, 10.0, 4], [0, 0, 1]])
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = np.arange(n)
    return rgb, d, K, c2w, [f"f{i}" for i in range(n)]


def test_nonfinite_pose_frames_are_dropped_with_a_warning_naming_them():
    rgb, d, K, c2w, names = _frames(4)
    c2w[2, 1, 3] = -np.inf
    with pytest.warns(UserWarning, match="f2"):
        s = Scene(rgb, d, K, c2w, names)
    assert s.names == ["f0", "f1", "f3"]
    assert s.c2w.shape == (3, 4, 4) and np.allclose(s.c2w[2, 0, 3], 3)


def test_non_rigid_pose_is_an_error_naming_the_frame():
    rgb, d, K, c2w, names = _frames()
    c2w[1, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="f1"):
        Scene(rgb, d, K, c2w, names)


def test_shape_mismatch_names_the_field():
    rgb, d, K, c2w, names = _frames()
    with pytest.raises(ValueError, match="depth"):
        Scene(rgb, d[:, :4], K, c2w, names)
    with pytest.raises(ValueError, match="rgb must be uint8"):
        Scene(rgb.astype(np.float32), d, K, c2w, names)


def test_singular_K_is_an_error():
    rgb, d, K, c2w, names = _frames()
    with pytest.raises(ValueError, match="not invertible"):
        Scene(rgb, d, np.zeros((3, 3)), c2w, names)


def test_millimetre_depth_is_reported_as_a_scale_error():
    rgb, d, K, c2w, names = _frames(depth=1500.0)
    with pytest.raises(ValueError, match="millimetres"):
        Scene(rgb, d, K, c2w, names)


def test_frame_without_valid_depth_is_reported():
    rgb, d, K, c2w, names = _frames()
    d[1] = 0
    with pytest.warns(UserWarning, match="f1"):
        Scene(rgb, d, K, c2w, names)


def test_lazy_frames_read_on_demand_and_check_shapes(tmp_path):
    calls = []

    def reader(path):
        calls.append(path.name)
        return np.full((8, 10), float(path.stem[1:]), np.float32)

    lazy = LazyFrames([tmp_path / f"d{i}.x" for i in range(5)], reader, (8, 10), np.float32)
    assert lazy.shape == (5, 8, 10) and calls == []
    assert lazy[3][0, 0] == 3.0 and calls == ["d3.x"]
    sub = lazy.select([4, 1])
    assert np.allclose(sub[:][:, 0, 0], [4, 1])
    bad = LazyFrames([tmp_path / "d0.x"], reader, (8, 11), np.float32)
    with pytest.raises(ValueError, match="expected"):
        bad[0]


def test_normalization_maps_backprojected_depth_into_unit_box():
    rgb, d, K, c2w, names = _frames()
    s = Scene(rgb, d, K, c2w, names)
    norm = s.normalization()
    pts = np.concatenate([camera.backproject(s.depth[i], s.K[i], s.c2w[i]) for i in range(3)])
    xn = norm.to_normalized(pts)
    assert np.abs(xn).max() <= 1.0
    assert np.abs(xn).max() > 0.8  # tight: the margin is 10 %
    assert np.allclose(norm.to_world(xn), pts)
    back = SceneNorm.from_json(norm.to_json())
    assert np.allclose(back.center, norm.center) and back.scale == norm.scale


def test_split_holds_out_every_kth_frame():
    rgb, d, K, c2w, names = _frames(10)
    s = Scene(rgb, d, K, c2w, names)
    train, test = s.split(4)
    assert set(train) | set(test) == set(range(10)) and not set(train) & set(test)
    assert list(test) == [2, 6]
    sub = s.select(test)
    assert sub.names == ["f2", "f6"] and np.allclose(sub.c2w[:, 0, 3], [2, 6])


def test_backproject_then_project_returns_the_pixel():
    K = np.array([[100.0, 0, 31.5], [0, 90.0, 23.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    if np.linalg.det(c2w[:3, :3]) < 0:
        c2w[:3, 0] *= -1
    c2w[:3, 3] = [1, 2, 3]
    depth = np.random.default_rng(1).uniform(0.5, 4, (48, 64)).astype(np.float32)
    pts = camera.backproject(depth, K, c2w)
    uv, z = camera.project(pts, K, c2w)
    grid = camera.pixel_grid(48, 64).reshape(-1, 2)
    assert np.allclose(uv, grid, atol=1e-6) and np.allclose(z, depth.reshape(-1), atol=1e-5)
    seen, pix = camera.visible(pts, K, c2w, depth, tol=1e-3)
    assert seen.all() and np.array_equal(pix, np.arange(48 * 64))
    behind = camera.backproject(depth + 0.5, K, c2w)  # same pixels, 0.5 m further
    seen_far, _ = camera.visible(behind, K, c2w, depth, tol=0.05)
    assert not seen_far.any()
