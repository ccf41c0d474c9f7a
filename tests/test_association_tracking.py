"""The tracking baseline: reprojection warp and frame-to-frame ids on a simple sequence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import assoc_scenes as sc
from panrecon_jax.association import associate, tracking
from panrecon_jax.config import load_config

REPO = Path(__file__).resolve().parents[1]


def test_warp_with_the_same_pose_is_the_identity():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, (20, 30)).astype(np.float32)
    depth[0, :5] = 0.0
    ids = rng.integers(0, 4, (20, 30))
    K = np.array([[25.0, 0, 14.5], [0, 25.0, 9.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = [0.3, -0.1, 2.0]
    out = tracking.warp_ids(depth, K, c2w, ids, depth, K, c2w, tol=0.01)
    np.testing.assert_array_equal(out[depth > 0], ids[depth > 0])
    assert (out[depth == 0] == -1).all()


def test_warp_of_a_sideways_step_shifts_a_fronto_parallel_plane():
    depth = np.full((20, 40), 2.0, np.float32)
    K = np.array([[20.0, 0, 19.5], [0, 20.0, 9.5], [0, 0, 1]])
    ids = np.tile(np.arange(40), (20, 1))
    prev, cur = np.eye(4), np.eye(4)
    cur[0, 3] = 0.3  # 0.3 m right at 2 m depth: 3 pixels
    out = tracking.warp_ids(depth, K, cur, ids, depth, K, prev, tol=0.01)
    np.testing.assert_array_equal(out[:, :37], ids[:, 3:])
    assert (out[:, 37:] == -1).all()  # these pixels were outside the previous frame


@pytest.fixture(scope="module")
def cfg():
    c = load_config(str(REPO / "configs" / "smoke.py")).association
    c.method = "tracking"
    return c


def test_tracker_keeps_two_ids_through_a_smooth_orbit(cfg):
    mesh, K, c2w, depth, inst, labels = sc.chair_beside_table(12)
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    assert res.method == "tracking" and res.num_instances == 2
    assert res.segment is None and res.graph is None
    for g in (1, 2):
        ids = np.unique(np.concatenate([lab.instance[inst[f] == g]
                                        for f, lab in enumerate(res.associated)]))
        assert ids.size == 1 and ids[0] > 0  # one id in every frame
    gt = mesh.vertex_attributes["instance"]
    for g in (1, 2):
        seen = res.vertex_instance[gt == g]
        seen = seen[seen > 0]
        assert seen.size > 0.4 * (gt == g).sum()  # the faces it sees (not bottom or back)
        assert (seen == np.bincount(seen).argmax()).mean() > 0.97
    assert set(res.instance_class[1:].tolist()) == {sc.CHAIR, sc.TABLE}
