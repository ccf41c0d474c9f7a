"""The ground-plane SDF prior: estimated from level cameras' depth, mapped into x_n."""

import numpy as np
import pytest

from panrecon_jax.config import load_config
from panrecon_jax.data.ground import estimate_ground_plane, plane_to_normalized, up_direction
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.train.batcher import TrainData
from panrecon_jax.train.loop import sdf_init_plane

# OpenCV camera looking along world +x, z up: camera x = world -y, camera y = world -z
LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
H, W, F = 48, 64, 40.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def _pitched(deg: float) -> np.ndarray:
    """LEVEL pitched down by `deg` degrees (about the camera x axis)."""
    a = np.radians(deg)
    tilt = np.array([[1.0, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])
    return LEVEL @ tilt


def _street_frames(ground_z: float, n: int = 4, pitch_deg: float = 3.0):
    """Cameras 1.6 m above a floor at ground_z, pitched down, a wall 10 m ahead and a kerb
    (a 15 cm step, a fifth of the floor); 1 % of pixels read 0.5 m too deep."""
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    dirs_c = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1)
    depth, c2w = [], []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, :3] = _pitched(pitch_deg)
        pose[:3, 3] = (2.0 * i, 0.0, ground_z + 1.6)
        w = dirs_c @ pose[:3, :3].T  # world direction per unit z-depth
        kerb = np.where(w[..., 1] < -0.25, 0.15, 0.0)  # the right fifth of the view
        down = np.minimum(w[..., 2], -1e-9)
        t_floor = np.where(w[..., 2] < 0, (ground_z + kerb - pose[2, 3]) / down, np.inf)
        d = np.minimum(t_floor, 10.0 / np.maximum(w[..., 0], 1e-9))
        d[rng.random(d.shape) < 0.01] += 0.5
        depth.append(d)
        c2w.append(pose)
    return np.asarray(depth, np.float32), np.repeat(K[None], n, 0), np.asarray(c2w)


def test_up_is_minus_camera_y_and_a_tilted_rig_is_refused():
    _, _, c2w = _street_frames(0.0, pitch_deg=0.0)
    np.testing.assert_allclose(up_direction(c2w), [0, 0, 1], atol=1e-12)
    _, _, pitched = _street_frames(0.0, pitch_deg=10.0)
    np.testing.assert_allclose(up_direction(pitched)[2], np.cos(np.radians(10.0)), atol=1e-12)
    spun = c2w.copy()
    spun[1::2, :3, 1] *= -1  # half the cameras upside down: no consistent up
    with pytest.raises(ValueError, match="ground_plane"):
        up_direction(spun)


@pytest.mark.parametrize("ground_z", [0.0, -3.2, 12.5])
def test_estimated_plane_is_the_floor_under_noise(ground_z):
    depth, Ks, c2w = _street_frames(ground_z)
    plane = estimate_ground_plane(depth, Ks, c2w, stride=1)
    # the pitched cameras' -y is 3 degrees off; the fitted plane is not
    assert np.degrees(np.arccos(up_direction(c2w)[2])) > 2.9
    np.testing.assert_allclose(plane[:3], [0, 0, 1], atol=1e-3)
    assert abs(plane[3] - ground_z) < 0.01


def test_no_depth_is_an_error_naming_the_setting():
    depth, Ks, c2w = _street_frames(0.0)
    with pytest.raises(ValueError, match="field.ground_plane"):
        estimate_ground_plane(np.zeros_like(depth), Ks, c2w)


def test_normalized_plane_holds_the_same_points():
    center, scale = np.array([40.0, -2.0, 5.0]), 50.0
    plane = plane_to_normalized((0.0, 0.0, 2.0, 0.6), center, scale)  # z = 0.3, n not unit
    on = np.array([[3.0, 7.0, 0.3], [-20.0, 1.0, 0.3]])
    x_n = (on - center) / scale
    np.testing.assert_allclose(x_n @ np.asarray(plane[:3]), plane[3], atol=1e-12)
    with pytest.raises(ValueError, match="field.ground_plane"):
        plane_to_normalized((0.0, 0.0, 1.0), center, scale)


def test_training_picks_the_configured_init():
    depth, Ks, c2w = _street_frames(-1.0)
    data = TrainData(np.zeros(depth.shape + (3,), np.uint8), depth, Ks, c2w)
    norm = SceneNorm(np.zeros(3), 10.0, -np.ones(3) * 10, np.ones(3) * 10)
    cfg = load_config("configs/smoke.py")
    assert sdf_init_plane(cfg, data, norm) is None  # the room default: a sphere
    cfg.field.sdf_init = "ground_plane"
    est = sdf_init_plane(cfg, data, norm)
    np.testing.assert_allclose(est, [0, 0, 1, -0.1], atol=2e-3)
    cfg.field.ground_plane = (0.0, 0.0, 1.0, 2.0)
    np.testing.assert_allclose(sdf_init_plane(cfg, data, norm), [0, 0, 1, 0.2])
    cfg.field.sdf_init = "box"
    with pytest.raises(ValueError, match="sdf_init"):
        sdf_init_plane(cfg, data, norm)
