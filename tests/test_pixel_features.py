"""The pixel-only DINOv2 stand-in (features.backend=simulated): reads no ground truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import REDKITCHEN
from panrecon_jax.data.sevenscenes import load_sevenscenes
from panrecon_jax.perception.features import feature_grid
from panrecon_jax.perception.pixel_features import PixelFeatures
from panrecon_jax.perception.stage import make_feature_model
from perception_toy import toy_config, toy_scene


def _all_features(scene, config) -> np.ndarray:
    model = make_feature_model(scene, config)
    return np.stack([model(np.asarray(scene.rgb[i]), i, n) for i, n in enumerate(scene.names)])


def test_default_backend_ignores_ground_truth_labels():
    config = toy_config()
    assert config.perception.features.backend == "simulated"
    scene = toy_scene(config, num_frames=3)
    base = _all_features(scene, config)
    rng = np.random.default_rng(0)
    sem_perm = rng.permutation(int(scene.semantic[:].max()) + 1).astype(np.uint16)
    inst_perm = rng.permutation(int(scene.instance[:].max()) + 1).astype(np.uint16)
    permuted = dataclasses.replace(scene, semantic=sem_perm[np.asarray(scene.semantic[:])],
                                   instance=inst_perm[np.asarray(scene.instance[:])])
    assert not np.array_equal(permuted.semantic, scene.semantic)
    np.testing.assert_array_equal(_all_features(permuted, config), base)
    unlabelled = dataclasses.replace(scene, semantic=None, instance=None)
    assert not unlabelled.has_labels
    np.testing.assert_array_equal(_all_features(unlabelled, config), base)
    # ... yet the features do follow the image: the frames pan, so their maps differ
    assert np.abs(base[0] - base[2]).max() > 1e-3


def test_shape_dtype_and_seeding():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (50, 37, 3), dtype=np.uint8)
    a = PixelFeatures(0)(rgb, 0, "a")
    assert a.shape == (*feature_grid((50, 37)), 384) == (4, 3, 384)
    assert a.dtype == np.float32 and np.isfinite(a).all() and a.std() > 0
    np.testing.assert_array_equal(PixelFeatures(0)(rgb, 5, "other name"), a)
    b = PixelFeatures(1)(rgb, 0, "a")
    assert np.abs(a - b).mean() > 0.1 * np.abs(a).mean()
    config = toy_config({"seed": 1})
    np.testing.assert_array_equal(PixelFeatures.from_config(config)(rgb, 0, "a"), b)


def _stripes(hw, color_a, color_b, period, rng):
    """uint8 [h, w, 3]: vertical stripes of two colours with a little pixel noise."""
    h, w = hw
    on = (np.arange(w) // (period // 2)) % 2 == 0
    img = np.where(on[None, :, None], color_a, color_b).astype(np.float64)
    img = np.broadcast_to(img, (h, w, 3)) + rng.normal(0, 4, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def _flat(hw, color, rng):
    return np.clip(np.full((*hw, 3), color, np.float64) + rng.normal(0, 4, (*hw, 3)), 0,
                   255).astype(np.uint8)


def test_look_alike_patches_are_close_unlike_ones_far():
    """Wood stripes here and there are near; grey checker and flat wood-mean colour are far."""
    rng = np.random.default_rng(2)
    wood, dark = (150, 100, 60), (110, 70, 40)
    part = (56, 70)  # 4 x 5 cells each
    img = np.concatenate([_stripes(part, wood, dark, 8, rng),
                          _flat(part, (130, 85, 50), rng),  # the stripes' mean colour, no texture
                          _stripes(part, (90, 150, 200), (60, 110, 160), 8, rng),  # blue stripes
                          _stripes(part, wood, dark, 8, rng)], 1)
    feats = PixelFeatures(0)(img, 0, "x")
    # interior cells of each part (skip the cells whose 3 x 3 context crosses a border)
    parts = [feats[1:3, 5 * k + 1:5 * k + 4].reshape(-1, 384) for k in range(4)]
    mean = [p.mean(0) for p in parts]
    same = np.linalg.norm(mean[0] - mean[3])
    spread = max(np.linalg.norm(p - m, axis=1).max() for p, m in zip(parts, mean))
    for other in (1, 2):
        assert np.linalg.norm(mean[0] - mean[other]) > 4 * max(same, spread), other


def test_runs_on_a_real_scan_without_labels():
    if not REDKITCHEN.is_dir():
        pytest.skip("redkitchen-50 absent")
    scene = load_sevenscenes(REDKITCHEN, max_frames=2)
    assert not scene.has_labels
    config = toy_config()
    feats = _all_features(scene, config)
    assert feats.shape == (2, *feature_grid((scene.height, scene.width)), 384)
    assert np.isfinite(feats).all() and feats.std() > 0


def test_bad_rgb_is_a_clear_error():
    model = PixelFeatures(0)
    with pytest.raises(ValueError, match="uint8"):
        model(np.zeros((20, 20, 3), np.float32), 0, "f")
    with pytest.raises(ValueError, match="'f'.*RGB"):
        model(None, 0, "f")
