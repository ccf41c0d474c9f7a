"""Feature maps: cell <-> pixel mapping, bilinear sampling, area pooling, the PCA to 64-d."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from panrecon_jax.perception.features import (PCA, area_pool, area_weights, feature_grid,
                                              fit_pca, sample_cells, sample_features)
from panrecon_jax.perception.pixel_features import PixelFeatures
from panrecon_jax.perception.simulated_features import OracleFeatures
from panrecon_jax.perception.stage import FEATURE_BACKENDS, make_feature_model
from perception_toy import toy_config, toy_scene


def test_feature_grid_is_the_ceil_patch_grid():
    assert feature_grid((240, 320)) == (18, 23)
    assert feature_grid((480, 640)) == (35, 46)
    assert feature_grid((14, 28)) == (1, 2)


def test_area_pool_matches_opencv_inter_area():
    rng = np.random.default_rng(0)
    x = rng.random((48, 64, 3)).astype(np.float32)
    ours = area_pool(x, (4, 5))
    theirs = cv2.resize(x, (5, 4), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(ours, theirs, atol=1e-5)
    np.testing.assert_allclose(area_weights(48, 4).sum(1), 1.0)


def test_cell_centres_sample_their_cell_exactly():
    rng = np.random.default_rng(1)
    feats = rng.standard_normal((4, 5, 3)).astype(np.float32)
    H, W = 48, 64
    i, j = np.meshgrid(np.arange(4), np.arange(5), indexing="ij")
    uv = np.stack([(j + 0.5) * W / 5 - 0.5, (i + 0.5) * H / 4 - 0.5], -1).reshape(-1, 2)
    np.testing.assert_allclose(sample_features(feats, uv, (H, W)), feats.reshape(-1, 3),
                               atol=1e-6)


@given(st.floats(-0.5, 63.5), st.floats(-0.5, 47.5))
def test_sampling_reproduces_a_linear_field(u, v):
    # A field linear in the cell coordinates is reproduced exactly away from the clamped rim.
    h, w, H, W = 4, 5, 48, 64
    i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    feats = np.stack([j * 2.0 + 1.0, i * -3.0, np.ones_like(i * 1.0)], -1).astype(np.float32)
    x = np.clip((u + 0.5) * w / W - 0.5, 0, w - 1)
    y = np.clip((v + 0.5) * h / H - 0.5, 0, h - 1)
    got = sample_features(feats, np.array([[u, v]]), (H, W))[0]
    np.testing.assert_allclose(got, [x * 2 + 1, y * -3, 1.0], atol=1e-4)


def test_sample_features_rejects_bad_shapes():
    with pytest.raises(ValueError, match="uv must be"):
        sample_features(np.zeros((2, 2, 1)), np.zeros((3, 3)), (4, 4))


def test_pca_captures_a_low_rank_signal():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.standard_normal((40, 3)))[0].T  # 3 orthonormal directions
    x = rng.standard_normal((5000, 3)) * [5.0, 3.0, 2.0] @ basis + 0.01 * rng.standard_normal(
        (5000, 40)) + 7.0
    pca = fit_pca(x, 6)
    assert pca.explained_ratio[:3].sum() > 0.999
    assert pca.explained_ratio[3:].sum() < 1e-3
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(6), atol=1e-5)
    np.testing.assert_allclose(pca.explained_variance[:3], [25, 9, 4], rtol=0.1)
    # round trip through the stored arrays
    again = PCA.from_arrays(pca.to_arrays())
    np.testing.assert_array_equal(again.transform(x[:10]), pca.transform(x[:10]))
    recon = pca.transform(x)[:, :3] @ pca.components[:3] + pca.mean
    assert np.abs(recon - x).max() < 0.1
    assert np.all(np.abs(pca.components).max(1) == pca.components.max(1))  # sign convention


def test_pca_rejects_too_many_dimensions():
    with pytest.raises(ValueError, match="pca_dim"):
        fit_pca(np.zeros((10, 4)), 8)


def test_sample_cells_draws_without_replacement_across_frames():
    picks = sample_cells(np.array([10, 20, 30]), 30, np.random.default_rng(0))
    assert sum(len(p) for p in picks) == 30
    assert all(len(np.unique(p)) == len(p) for p in picks)
    assert all(p.max(initial=0) < n for p, n in zip(picks, [10, 20, 30]))
    everything = sample_cells(np.array([3, 4]), 100, np.random.default_rng(0))
    assert [len(p) for p in everything] == [3, 4]


def test_feature_backends_by_name():
    """`simulated` is the pixel stand-in (default); the GT oracle only by its own name."""
    config = toy_config()
    scene = toy_scene(config, num_frames=2)
    assert config.perception.features.backend == "simulated"
    assert isinstance(make_feature_model(scene, config), PixelFeatures)
    config.perception.features.backend = "oracle"
    with pytest.warns(UserWarning, match="oracle"):
        oracle = make_feature_model(scene, config)
    assert isinstance(oracle, OracleFeatures)
    assert oracle(None, 0, scene.names[0]).shape == (*feature_grid((120, 160)), 384)
    config.perception.features.backend = "dino"
    with pytest.raises(ValueError, match="features.backend must be one of") as err:
        make_feature_model(scene, config)
    assert all(repr(name) in str(err.value) for name in FEATURE_BACKENDS)
    assert {"simulated", "oracle"} <= set(FEATURE_BACKENDS)
