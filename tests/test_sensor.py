"""Simulated sensor: depth noise / quantisation / dropout, RGB noise and exposure, pose drift,
`clean` is exact, and the exact poses and depth never reach training."""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from panrecon_jax.config import load_config
from panrecon_jax.data import camera, sensor, synthetic
from panrecon_jax.train.batcher import TrainData
from tests.conftest import REPO

H, W = 64, 80
K = np.array([[70.0, 0, (W - 1) / 2], [0, 70.0, (H - 1) / 2], [0, 0, 1]])
BRIGHT = np.full((H, W, 3), 180, np.uint8)


def _cfg(**over):
    cfg = load_config(str(REPO / "configs" / "smoke.py")).data.synthetic
    cfg = cfg.copy_and_resolve_references()
    for k, v in over.items():
        cfg[k] = v
    return cfg


def _plane_depth(angle_deg: float, dist_m: float) -> np.ndarray:
    """z-depth [H, W] of a plane at dist_m along the optical axis, normal tilted by angle_deg."""
    a = np.radians(angle_deg)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])
    rays = camera.camera_dirs(K, camera.pixel_grid(H, W).astype(np.float64))
    t = (n @ np.array([0, 0, dist_m])) / (rays @ n)
    return np.where(t > 0, t, 0.0)


# ---- depth ------------------------------------------------------------------------------
@pytest.mark.parametrize("z", [0.8, 2.0, 3.5, 5.0, 7.0])
def test_depth_noise_std_follows_the_kinect_formula(z):
    cfg = _cfg(depth_disparity_step_px=0.0)
    rng = np.random.default_rng(0)
    depth = np.full((200, 200), z)
    err = sensor.depth_camera_noise(depth, cfg, rng) - z
    expected = 0.0012 + 0.0019 * (z - 0.4) ** 2  # Nguyen et al. 2012, the config's values
    assert err.std() == pytest.approx(expected, rel=0.1)
    assert abs(err.mean()) < 0.05 * expected


def test_depth_is_quantised_in_disparity_steps_growing_with_z_squared():
    cfg = _cfg(depth_sigma_a_m=0.0, depth_sigma_b_per_m2=0.0)
    for z in (1.0, 2.0, 4.0):
        ramp = np.linspace(z - 0.2, z + 0.2, 4000)[None]
        levels = np.unique(sensor.depth_camera_noise(ramp, cfg, np.random.default_rng(0)))
        step = 0.125 * z ** 2 / (580.0 * 0.075)
        gaps = np.diff(levels)
        near = np.abs(levels[:-1] - z) < 0.1
        assert np.median(gaps[near]) == pytest.approx(step, rel=0.05)


def test_noise_with_quantisation_matches_the_combined_std():
    cfg = _cfg()
    z = 3.0
    err = sensor.depth_camera_noise(np.full((300, 300), z), cfg, np.random.default_rng(1)) - z
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    step = 0.125 * z ** 2 / (580.0 * 0.075)
    assert err.std() == pytest.approx(np.sqrt(sigma ** 2 + step ** 2 / 12), rel=0.1)


def test_nothing_outside_the_range_limit():
    cfg = _cfg()
    rng = np.random.default_rng(0)
    assert not sensor.depth_camera_noise(np.full((20, 20), 9.0), cfg, rng).any()
    assert not sensor.depth_camera_noise(np.full((20, 20), 0.2), cfg, rng).any()
    assert sensor.depth_camera_noise(np.full((20, 20), 4.0), cfg, rng).all()


def test_grazing_surfaces_drop_frontal_ones_do_not():
    cfg = _cfg(edge_deg=89.99)  # the grazing term alone (86 deg is beyond the edge angle)
    rng = np.random.default_rng(0)
    centre = (slice(H // 2 - 8, H // 2 + 8), slice(W // 2 - 8, W // 2 + 8))
    frontal = sensor.dropout_mask(_plane_depth(0.0, 2.0), BRIGHT, K, cfg, rng, dense=True)
    tilted = sensor.dropout_mask(_plane_depth(50.0, 2.0), BRIGHT, K, cfg, rng, dense=True)
    grazing = sensor.dropout_mask(_plane_depth(86.0, 2.0), BRIGHT, K, cfg, rng, dense=True)
    assert not frontal.any()
    assert not tilted[centre].any()
    # the exact ray-normal angle of each pixel gives the expected logistic drop rate
    rays = camera.camera_dirs(K, camera.pixel_grid(H, W).astype(np.float64))
    n = np.array([np.sin(np.radians(86.0)), 0.0, -np.cos(np.radians(86.0))])
    angle = np.degrees(np.arccos(np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)))
    # the plane's far side is behind the camera; pixels next to that have no normal
    seen = ndimage.minimum_filter(_plane_depth(86.0, 2.0) > 0, size=3)[centre]
    expected = 1 / (1 + np.exp(-(angle[centre][seen] - 78.0) / 2.0))
    assert expected.mean() > 0.8
    assert grazing[centre][seen].mean() == pytest.approx(expected.mean(), abs=0.06)
    assert sensor.dropout_mask(_plane_depth(86.0, 2.0), BRIGHT, K, _cfg(), rng,
                               dense=True)[centre][seen].mean() > 0.9  # with the edge term
    cos = sensor.depth_normals_cos(_plane_depth(60.0, 2.0), K)
    assert np.degrees(np.arccos(cos[H // 2, W // 2])) == pytest.approx(60.0, abs=0.5)


def test_depth_edges_drop_and_flat_parts_stay():
    cfg = _cfg()
    depth = np.full((H, W), 3.0)
    depth[20:40, 30:50] = 1.5  # a box in front of a wall
    drop = sensor.dropout_mask(depth, BRIGHT, K, cfg, np.random.default_rng(0), dense=True)
    edge = np.zeros((H, W), bool)
    edge[19:41, 29:51] = True
    edge[21:39, 31:49] = False  # the one-pixel rings either side of the jump
    assert drop[edge].all()
    assert not drop[~edge].any()


def test_dark_surfaces_get_holes_bright_ones_do_not():
    cfg = _cfg()
    depth = np.full((H, W), 2.0)
    dark = np.full((H, W, 3), 5, np.uint8)  # luminance 0.02 -> loss prob 0.8 * (1 - 0.02/0.12)
    rates = [sensor.dropout_mask(depth, dark, K, cfg, np.random.default_rng(s), dense=False).mean()
             for s in range(20)]
    assert np.mean(rates) == pytest.approx(0.8 * (1 - 0.0196 / 0.12), abs=0.08)
    assert not sensor.dropout_mask(depth, BRIGHT, K, cfg, np.random.default_rng(0),
                                   dense=False).any()


def test_lidar_range_noise_is_along_the_ray():
    depth = np.full((H, W), 10.0)
    rng = np.random.default_rng(0)
    errs = np.stack([sensor.lidar_range_noise(depth, K, 0.02, rng) - depth for _ in range(50)])
    ray_len = np.linalg.norm(camera.camera_dirs(K, camera.pixel_grid(H, W)), axis=-1)
    range_err = errs * ray_len  # z-error times metres of range per metre of z
    assert range_err.std() == pytest.approx(0.02, rel=0.05)
    assert np.abs(range_err.std(0)[0, 0] / range_err.std(0)[H // 2, W // 2] - 1) < 0.3


# ---- rgb and poses -----------------------------------------------------------------------
def test_rgb_shot_and_read_noise_std():
    cfg = _cfg(exposure_sigma=0.0, white_balance_sigma=0.0, motion_blur=0.0)
    grey = np.full((3, H, W, 3), 128, np.uint8)
    c2w = np.tile(np.eye(4), (3, 1, 1))
    out = sensor.noisy_rgb(grey, np.full((3, H, W), 2.0), np.stack([K] * 3), c2w, cfg, seed=0)
    x = 128 / 255 * 2000.0
    expected = np.sqrt(x + 6.0 ** 2) / 2000.0 * 255.0
    assert out.astype(float).std() == pytest.approx(np.sqrt(expected ** 2 + 1 / 12), rel=0.1)


def test_motion_blur_kernel_is_a_normalised_line():
    k = sensor.line_kernel(np.array([4.0, 0.0]))
    assert k.sum() == pytest.approx(1.0)
    assert k.shape == (5, 5) and k[2].sum() == pytest.approx(1.0)  # all weight on the row


def test_random_walk_starts_at_zero_and_has_the_stated_final_rms():
    rng = np.random.default_rng(0)
    walks = np.stack([sensor.random_walk(rng, 100, 0.02, 0.9) for _ in range(400)])
    assert not walks[:, 0].any()
    assert np.sqrt((np.linalg.norm(walks[:, -1], axis=1) ** 2).mean()) == pytest.approx(0.02,
                                                                                      rel=0.15)
    steps = np.linalg.norm(np.diff(walks, axis=1), axis=-1)
    assert steps.max() < 0.01  # smooth: no frame-to-frame jump of a centimetre


# ---- the scene ---------------------------------------------------------------------------
def _room_config(**over):
    base = {"data.synthetic.num_frames": 12, "data.synthetic.height": 48,
            "data.synthetic.width": 64}
    base.update({f"data.synthetic.{k}": v for k, v in over.items()})
    return load_config(str(REPO / "configs" / "smoke.py"), base)


@pytest.fixture(scope="module")
def rooms():
    config = _room_config()
    exact = synthetic.make_room(config.data.synthetic, seed=int(config.seed))
    return exact, synthetic.make_synthetic_scene(config)


def test_clean_sensor_gives_the_exact_scene_bit_for_bit(rooms):
    exact, _ = rooms
    clean = synthetic.make_synthetic_scene(_room_config(sensor="clean"))
    for key in ("rgb", "depth", "semantic", "instance", "c2w", "K"):
        np.testing.assert_array_equal(getattr(clean, key), getattr(exact, key), err_msg=key)
    assert clean.gt_c2w is None and clean.gt_depth is None


def test_realistic_scene_keeps_exact_values_for_evaluation_only(rooms):
    exact, real = rooms
    np.testing.assert_array_equal(real.gt_c2w, exact.c2w)
    np.testing.assert_array_equal(real.gt_depth, exact.depth)
    np.testing.assert_array_equal(real.eval_c2w, exact.c2w)
    np.testing.assert_array_equal(real.eval_depth(3), exact.depth[3])
    np.testing.assert_array_equal(real.semantic, exact.semantic)
    had = exact.depth > 0
    dropped = 1 - (real.depth[had] > 0).mean()
    assert 0.005 < dropped < 0.3
    assert not real.depth[~had].any()
    both = had & (real.depth > 0)
    err = np.abs(real.depth[both] - exact.depth[both])
    assert 5e-4 < np.median(err) < 0.03


def test_realistic_scene_is_deterministic(rooms):
    _, real = rooms
    again = synthetic.make_synthetic_scene(_room_config())
    for key in ("rgb", "depth", "c2w"):
        np.testing.assert_array_equal(getattr(again, key), getattr(real, key), err_msg=key)


def test_pose_drift_is_anchored_and_small(rooms):
    _, real = rooms
    np.testing.assert_array_equal(real.c2w[0], real.gt_c2w[0])
    trans = np.linalg.norm(real.c2w[:, :3, 3] - real.gt_c2w[:, :3, 3], axis=1)
    rel = real.c2w[:, :3, :3] @ np.swapaxes(real.gt_c2w[:, :3, :3], 1, 2)
    rot = np.degrees(Rotation.from_matrix(rel).magnitude())
    assert 1e-3 < trans[-1] < 0.06 and trans.max() < 0.08
    assert 0.01 < rot[-1] < 1.0 and rot.max() < 1.5
    assert (trans[1:] > 0).all()


def test_exposure_changes_from_frame_to_frame(rooms):
    exact, real = rooms
    ratio = (real.rgb.reshape(len(real.rgb), -1).astype(float).mean(1)
             / exact.rgb.reshape(len(exact.rgb), -1).astype(float).mean(1))
    assert np.std(ratio) > 0.01 and np.abs(np.log(ratio)).max() < 0.2
    assert np.abs(np.diff(ratio)).max() > 0.01


def test_unknown_sensor_mode_is_an_error_naming_the_key():
    with pytest.raises(ValueError, match="data.synthetic.sensor"):
        synthetic.make_synthetic_scene(_room_config(sensor="perfect"))


def test_street_defaults_to_lidar_with_range_noise():
    config = load_config(str(REPO / "configs" / "synthetic_street.py"),
                         {"data.synthetic.num_frames": 3, "data.synthetic.height": 48,
                          "data.synthetic.width": 64})
    assert config.data.synthetic.street_depth == "lidar"
    street = synthetic.make_synthetic_scene(config)
    gt = np.asarray(street.gt_depth)
    assert (gt > 0).mean() < 0.6  # sparse
    both = (gt > 0) & (street.depth > 0)
    assert not street.depth[gt == 0].any()
    err = np.abs(street.depth[both] - gt[both])
    assert 0.005 < np.median(err) < 0.03  # cm-level, not the z^2 model's metres at 50 m


# ---- nothing exact reaches training ---------------------------------------------------------
def test_training_rays_use_the_drifted_poses(rooms):
    _, real = rooms
    train, _ = real.split(4)
    data = TrainData.from_scene(real.select(train))
    np.testing.assert_array_equal(data.c2w, real.c2w[train])
    np.testing.assert_array_equal(data.depth, real.depth[train])
    assert np.abs(data.c2w[1:] - real.gt_c2w[train][1:]).max() > 1e-5


def test_the_training_data_path_never_reads_the_exact_poses_or_depth(tmp_path, monkeypatch):
    from panrecon_jax import pipeline, stages

    make = synthetic.make_synthetic_scene

    def poisoned(config):
        scene = make(config)
        scene.gt_c2w = np.full_like(scene.gt_c2w, np.nan)
        scene.gt_depth = np.full_like(scene.gt_depth, np.nan)
        return scene

    monkeypatch.setattr(synthetic, "make_synthetic_scene", poisoned)
    config = _room_config()
    config.workdir = str(tmp_path)
    r = pipeline.Run(config, log=lambda s: None)
    assert np.isnan(r.scene.gt_c2w).all()
    # (the simulated perception is a stand-in driven by the GT labels, not checked here)
    train = stages._train_scene(r)
    dev = TrainData.from_scene(train).to_device(r.norm)
    assert np.isfinite(r.norm.center).all() and np.isfinite(r.norm.scale)
    np.testing.assert_array_equal(np.asarray(dev.c2w), train.c2w.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(dev.depth), train.depth)
    assert np.isfinite(np.asarray(dev.depth)).all()
