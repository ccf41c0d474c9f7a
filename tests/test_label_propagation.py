"""Label propagation through the distilled DINO features beats nearest-known-label filling.

The semantic head is classify o distill (field/model.py): class logits are a function of the
distilled feature v. The end-to-end test hides every chair pixel in the east half of the
synthetic room in every frame (evaluation/propagation.py, panrecon_jax/propagation.py) and
compares the stage-2 field's labels there with filling each unknown pixel with the label of
the nearest labelled 3D point: on oracle features (read from GT) the field finds more hidden
chair pixels; on the pixel-only stand-in it finds a third of them, fewer than nearest-known
filling (see the tests' measured numbers).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panrecon_jax.config import class_registry, load_config
from panrecon_jax.data import camera
from panrecon_jax.data.synthetic import make_synthetic_scene
from panrecon_jax.evaluation import propagation as prop
from panrecon_jax.field import heads, losses, model
from panrecon_jax.geometry.views import label_images
from panrecon_jax.perception.simulated_features import DINO_PATCH
from panrecon_jax.propagation import HiddenRegion, compare_propagation, render_pixel_labels
from tests.conftest import REPO

SMOKE = str(REPO / "configs" / "smoke.py")


# ---- the semantic head ------------------------------------------------------------------

# The end-to-end setting (see its test); the head tests share its field, so init compiles once.
E2E = {"data.synthetic.num_frames": 20, "data.synthetic.height": 60, "data.synthetic.width": 80,
       "field.semantic_hidden": 128, "field.sampling.n_importance": 0,
       "field.sampling.n_uniform": 8, "train.steps": 400, "train.stage2_init": "scratch",
       "train.stage2_frozen": False,
       "train.log_every": 100, "train.ckpt_every": 400}


@pytest.fixture(scope="module")
def labelled_field():
    config = load_config(SMOKE, E2E)
    params = model.init_field(jax.random.PRNGKey(3), config.field,
                              num_classes=class_registry(config).num_classes,
                              num_instances=int(config.field.max_instances), labels=True)
    x = jax.random.uniform(jax.random.PRNGKey(4), (64, 3), jnp.float32, -0.9, 0.9)
    return config, params, x


def test_semantic_logits_are_the_classifier_of_the_distilled_feature(labelled_field):
    config, params, x = labelled_field
    spec = model.FieldSpec.from_config(config.field)
    q = jax.jit(lambda p, x: model.query(p, x, jnp.ones_like(x), spec, labels=True))(params, x)
    again = heads.mlp_apply(params["semantic"]["classify"], q["feature"], jax.nn.relu)
    np.testing.assert_allclose(q["semantic_logits"][:, 1:], again, rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(q["semantic_logits"][:, 0]) == model.UNKNOWN_LOGIT)
    assert q["feature"].shape == (64, int(config.field.feature_dim))


@pytest.mark.parametrize("factor", [0.0, 0.3, 1.0])
def test_scale_grad_keeps_the_value_and_scales_the_gradient(factor):
    x = jnp.array([0.5, -2.0, 3.0])
    np.testing.assert_array_equal(model.scale_grad(x, factor), x)
    g = jax.grad(lambda v: jnp.sum(model.scale_grad(v, factor) ** 2))(x)
    np.testing.assert_allclose(g, factor * 2 * x, rtol=1e-6)


@pytest.mark.parametrize("factor", [0.0, 1.0])
def test_class_loss_reaches_the_distiller_only_when_co_supervised(labelled_field, factor):
    config, params, x = labelled_field
    spec = dataclasses.replace(model.FieldSpec.from_config(config.field),
                               semantic_feature_grad=factor)
    labels = jnp.arange(64) % class_registry(config).num_classes + 1

    def class_loss(p):
        q = model.query(p, x, jnp.ones_like(x), spec, labels=True)
        probs = jax.nn.softmax(q["semantic_logits"], axis=-1)
        return losses.cross_entropy(probs=probs, labels=labels, mask=jnp.ones(64))

    g = jax.jit(jax.grad(class_loss))(params)
    distill = sum(float(jnp.abs(v).sum()) for v in jax.tree.leaves(g["semantic"]["distill"]))
    grid = float(jnp.abs(g["grid"]["semantic"]).sum())
    classify = sum(float(jnp.abs(v).sum()) for v in jax.tree.leaves(g["semantic"]["classify"]))
    assert classify > 0
    assert (distill > 0 and grid > 0) if factor else (distill == 0 and grid == 0)


# ---- the scores -------------------------------------------------------------------------

def test_pixel_points_project_back_to_their_pixels():
    rng = np.random.default_rng(0)
    K = np.array([[[30.0, 0, 9.5], [0, 30.0, 7.5], [0, 0, 1]]] * 2)
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, :3, 3] = [0.3, -0.2, 0.1]
    depth = rng.uniform(0.5, 3.0, (2, 16, 20)).astype(np.float32)
    depth[0, 3, 4] = 0.0
    pts = prop.pixel_points(depth, K, c2w)
    assert np.isnan(pts[0, 3, 4]).all() and np.isfinite(pts[1]).all()
    uv, z = camera.project(pts[1].reshape(-1, 3), K[1], c2w[1])
    np.testing.assert_allclose(uv, camera.pixel_grid(16, 20).reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(z, depth[1].reshape(-1), rtol=1e-6)


def test_hide_class_and_nearest_known_labels():
    sem = np.array([[[1, 2, 2, 3]]], np.uint16)
    inst = np.array([[[0, 5, 6, 0]]], np.uint16)
    region = np.array([[[True, False, True, True]]])
    s, i, hidden = prop.hide_class(sem, inst, region, class_id=2)
    np.testing.assert_array_equal(s, [[[1, 2, 0, 3]]])
    np.testing.assert_array_equal(i, [[[0, 5, 0, 0]]])
    np.testing.assert_array_equal(hidden, [[[False, False, True, False]]])
    pts = np.array([[[[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]]], np.float64)
    out = prop.nearest_known_labels(pts, s, np.array([[2.1, 0, 0], [1.9, 0, 0], [0.2, 0, 0]]))
    np.testing.assert_array_equal(out, [3, 2, 1])
    with pytest.raises(ValueError, match="no labelled pixel"):
        prop.nearest_known_labels(pts, np.zeros_like(s), pts[0, 0])


def test_class_scores_penalise_predicting_the_class_everywhere():
    gt = np.array([4, 4, 4, 1, 1, 1, 2, 2])
    hidden = np.array([True, True, False, False, False, False, False, False])
    everywhere = prop.class_scores(np.full(8, 4), gt, hidden, class_id=4)
    exact = prop.class_scores(gt, gt, hidden, class_id=4)
    assert everywhere["hidden_acc"] == exact["hidden_acc"] == 1.0
    assert everywhere["class_iou"] == pytest.approx(3 / 8) and exact["class_iou"] == 1.0
    assert everywhere["acc"] == pytest.approx(3 / 8) and exact["acc"] == 1.0


# ---- end to end -------------------------------------------------------------------------
# Setting (tiny, for CPU CI): configs/smoke.py with 20 frames of 80x60 (E2E), the semantic
# head at the base config's 128 hidden units (smoke's 32 learns the rare chair class too
# slowly for 400 steps), 18 samples per ray (no importance pass), 400 stage-2 steps from
# scratch. The feature stand-in uses a 4 px patch: 14 px scaled from the base config's 320 px
# frames to these 80 px ones, so the feature grid (15 x 20) is the base one (with 14 px an
# 80x60 frame has 5 x 6 cells and a chair is a fraction of one). Scored on every 2nd row and
# column of the training views' east half, seed-drawn room of seed 0. Chairs of one dining
# set straddle the middle, so nearest-known filling is strong here (hidden-chair acc 0.46).

PATCH = round(DINO_PATCH * 80 / load_config(str(REPO / "configs" / "base.py"))
              .data.synthetic.width)


def _compare(tmp_path, **overrides):
    config = load_config(SMOKE, {**E2E, **overrides})
    scene = make_synthetic_scene(config)
    result = compare_propagation(config, scene, tmp_path, region=HiddenRegion("chair", 0),
                                 patch=PATCH, stride=2)
    print(result)
    assert result["pixels"]["hidden"] > 500 and result["pixels"]["labelled_class"] > 500
    return config, scene, result


def test_oracle_features_propagate_labels_beyond_nearest_known_filling(tmp_path):
    """The mechanism, on ORACLE features (made from the GT labels): classes travel with v.

    With the class loss detached from v (semantic_feature_grad 0) the class of a point is
    read off its distilled feature alone, so chairs never labelled in the east half are found
    where their features look like the labelled chairs'. Measured (oracle, grad 0):
    hidden-chair accuracy 0.56 propagated vs 0.46 nearest-known, chair IoU 0.42 vs 0.46
    (its over-labelling costs as much as it finds), region accuracy 0.90 vs 0.97.
    """
    with pytest.warns(UserWarning, match="oracle"):
        _, _, result = _compare(tmp_path, **{"perception.features.backend": "oracle",
                                             "field.semantic_feature_grad": 0.0})
    assert result["features"]["reads_ground_truth"]
    prop_s, near_s = result["propagated"], result["nearest_known"]
    assert prop_s["hidden_acc"] > near_s["hidden_acc"] + 0.05, result
    assert prop_s["class_iou"] > 0.3, result  # the chair class is found, not smeared everywhere
    assert prop_s["acc"] > 0.75, result  # the other classes of the region stay right


def test_pixel_features_find_hidden_chairs_but_not_beyond_nearest_known(tmp_path):
    """On the pixel-only stand-in (the default backend), co-supervised as the paper's.

    Measured (simulated, semantic_feature_grad 1): hidden-chair accuracy 0.34 propagated vs
    0.46 nearest-known, chair IoU 0.28 vs 0.46, region accuracy 0.92 vs 0.97: a third of the
    never-labelled chair pixels are found, but appearance alone (wooden chairs look like the
    wooden table) does not beat copying the nearest labelled point here (nor on seeds 1 and
    2: hidden-chair 0.40 vs 0.53, 0.51 vs 0.71). With grad 0 the pixel features fail outright
    (0.06 / 0.05 / 0.73). The floors below are about 2/3 of the seed-0 values; they fail if
    the chair class is lost in the region.
    """
    config, scene, result = _compare(tmp_path, **{"field.semantic_feature_grad": 1.0})
    assert result["features"] == {"backend": "simulated", "reads_ground_truth": False,
                                  "patch": PATCH}
    prop_s = result["propagated"]
    assert prop_s["hidden_acc"] > 0.2, result
    assert prop_s["class_iou"] > 0.18, result
    assert prop_s["acc"] > 0.85, result

    # the per-pixel renderer is label_images restricted to the pixels
    from panrecon_jax.train import loop
    params = loop.load_params(config, 2, tmp_path / "stage2")
    norm, registry = scene.normalization(), class_registry(config)
    frame = 5
    image = label_images(params, scene.K[frame], scene.c2w[frame], scene.height, scene.width,
                         norm, config.field, registry.thing_mask())["semantic"]
    pix = np.arange(0, scene.height * scene.width, 7)
    got = render_pixel_labels(params, scene, norm, config.field, registry.thing_mask(),
                              np.full(len(pix), frame), pix)
    np.testing.assert_array_equal(got, image.reshape(-1)[pix])
