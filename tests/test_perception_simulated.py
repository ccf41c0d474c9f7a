"""The simulated Grounded-SAM and DINOv2: calibration, failure modes, seeding, propagation."""

from __future__ import annotations

import numpy as np
import pytest

from panrecon_jax.config import class_registry, load_config
from panrecon_jax.perception.features import feature_grid
from panrecon_jax.perception.label_prep import prepare_labels
from panrecon_jax.perception.quality import frame_quality
from panrecon_jax.perception.simulated_features import OracleFeatures, class_embeddings
from panrecon_jax.perception.simulated_masks import (PRESETS, SimulatedMasks, resolve_params,
                                                     simulate_detections)
from perception_toy import CONFIGS, toy_config, toy_scene

# Calibration targets of the raw per-frame labels on the synthetic room (frame-averaged
# mIoU, see panrecon_jax/perception/quality.py): realistic 55-65 on the full 100-frame room;
# a 24-frame room at 160 x 120 sees fewer views, so the band here is wider.
TARGETS = {"easy": (0.72, 0.95), "realistic": (0.50, 0.72), "hard": (0.2, 0.48)}


def labels_of(model, scene, indices):
    return [prepare_labels(model(None, i, n), model.registry, (scene.height, scene.width))
            for i, n in zip(indices, [scene.names[i] for i in indices])]


@pytest.fixture(scope="module")
def room():
    synthetic = pytest.importorskip("panrecon_jax.data.synthetic")
    config = load_config(str(CONFIGS / "synthetic_room.py"), {
        "data.synthetic.num_frames": 24, "data.synthetic.height": 120,
        "data.synthetic.width": 160})
    return config, synthetic.make_synthetic_scene(config)


def test_presets_meet_their_calibration_targets(room):
    config, scene = room
    scores = {}
    for preset in PRESETS:
        config.perception.simulated.preset = preset
        model = SimulatedMasks(scene, config)
        idx = range(scene.num_frames)
        truth = [model.true_labels(i) for i in idx]
        q = frame_quality(labels_of(model, scene, idx), [t[0] for t in truth],
                          [t[1] for t in truth], model.registry)
        scores[preset] = q["miou"]
        lo, hi = TARGETS[preset]
        assert lo <= q["miou"] <= hi, (preset, q)
    config.perception.simulated.preset = "realistic"
    assert scores["easy"] > scores["realistic"] > scores["hard"]


def test_same_seed_same_labels_other_seed_other_labels():
    config = toy_config()
    scene = toy_scene(config)
    a = labels_of(SimulatedMasks(scene, config), scene, [2])[0]
    b = labels_of(SimulatedMasks(scene, config), scene, [2])[0]
    np.testing.assert_array_equal(a.semantic, b.semantic)
    np.testing.assert_array_equal(a.instance, b.instance)
    other = toy_config({"seed": 1})
    c = labels_of(SimulatedMasks(scene, other), scene, [2])[0]
    assert (c.semantic != a.semantic).any()


def test_instance_ids_are_random_per_frame():
    config = toy_config({"perception.simulated.preset": "easy"})
    scene = toy_scene(config, num_frames=8)
    model = SimulatedMasks(scene, config)
    ids = []
    for lab, gt in zip(labels_of(model, scene, range(8)), scene.instance):
        table = np.asarray(gt) == 3  # GT table: the same object in every frame
        ids.append(np.bincount(lab.instance[table]).argmax())
    assert len(set(ids)) > 2, ids


def test_unprompted_classes_stay_unknown():
    config = toy_config({"perception.simulated.preset": "easy",
                         "perception.simulated.false_pos": 0.0,
                         "perception.simulated.boundary_px": 0.0,
                         "perception.simulated.jagged": 0.0})
    scene = toy_scene(config)
    window = scene.classes.id_of("window")
    for lab, gt in zip(labels_of(SimulatedMasks(scene, config), scene, range(6)), scene.semantic):
        assert (lab.semantic[np.asarray(gt) == window] == 0).all()


def test_small_and_border_cut_instances_are_missed_more():
    registry = class_registry(toy_config())
    sem = np.full((120, 160), registry.id_of("floor"), np.int64)
    inst = np.zeros_like(sem)
    for iid, (y0, y1, x0, x1) in {1: (40, 80, 50, 110), 2: (10, 16, 10, 16),
                                  3: (40, 80, 130, 160)}.items():
        sem[y0:y1, x0:x1] = registry.id_of("table")
        inst[y0:y1, x0:x1] = iid
    params = dict(PRESETS["realistic"], confusion=0.0, over_seg=0.0, under_seg=0.0,
                  false_pos=0.0)
    found = np.zeros(4)
    trials = 150
    for seed in range(trials):
        dets = simulate_detections(sem, inst, registry, params, np.random.default_rng(seed))
        for d in dets:
            hits = np.bincount(inst[d.mask], minlength=4)[1:]
            if d.class_id == registry.id_of("table") and hits.any():
                found[hits.argmax() + 1] += 1
    big, small, border = found[1:] / trials
    assert big > border > small, found
    assert big > 0.85 and small < 0.7, found  # expected about 0.92, 0.55, 0.77


def test_confusion_only_swaps_to_prompted_look_alikes():
    registry = class_registry(toy_config())
    sem = np.full((60, 80), registry.id_of("wall"), np.int64)
    inst = np.zeros_like(sem)
    sem[10:50, 10:40], inst[10:50, 10:40] = registry.id_of("chair"), 1
    sem[10:50, 45:75], inst[10:50, 45:75] = registry.id_of("lamp"), 2
    params = dict(PRESETS["easy"], confusion=1.0, false_pos=0.0)
    names = set()
    for seed in range(20):
        for d in simulate_detections(sem, inst, registry, params, np.random.default_rng(seed)):
            if registry.classes[d.class_id - 1].thing:
                names.add(registry.names[d.class_id - 1])
    assert names <= {"sofa", "plant"} and names  # chair -> sofa, lamp -> plant


def test_config_knobs_override_the_preset():
    config = toy_config({"perception.simulated.preset": "hard",
                         "perception.simulated.confusion": 0.0})
    params = resolve_params(config.perception.simulated)
    assert params["confusion"] == 0.0
    assert params["stuff_miss"] == PRESETS["hard"]["stuff_miss"]
    config.perception.simulated.preset = "medium"
    with pytest.raises(ValueError, match="preset must be one of"):
        resolve_params(config.perception.simulated)


def test_simulated_backends_need_ground_truth():
    config = toy_config()
    scene = toy_scene(config)
    scene.semantic = None
    with pytest.raises(ValueError, match="needs ground-truth labels"):
        SimulatedMasks(scene, config)
    with pytest.raises(ValueError, match="needs ground-truth labels"):
        OracleFeatures(scene, config)


def test_look_alike_classes_embed_closer():
    registry = class_registry(toy_config())
    emb = class_embeddings(registry, 384, 0.5, np.random.default_rng(0))
    cos = emb @ emb.T
    chair, sofa, lamp = (registry.id_of(n) for n in ("chair", "sofa", "lamp"))
    assert cos[chair, sofa] > 0.35 and abs(cos[chair, lamp]) < 0.2
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, rtol=1e-6)


def test_features_propagate_labels_to_unknown_pixels(room):
    """Nearest-class-centroid on the features labels unknown cells well, but not perfectly."""
    config, scene = room
    masks, feats = SimulatedMasks(scene, config), OracleFeatures(scene, config)
    x, pred, truth = [], [], []
    for i in range(0, scene.num_frames, 2):
        f = feats(None, i, scene.names[i])
        h, w = f.shape[:2]
        assert (h, w) == feature_grid((scene.height, scene.width))
        rows = ((np.arange(h) + 0.5) * scene.height / h).astype(int)
        cols = ((np.arange(w) + 0.5) * scene.width / w).astype(int)
        lab = labels_of(masks, scene, [i])[0]
        x.append(f.reshape(h * w, -1))
        pred.append(lab.semantic[rows][:, cols].reshape(-1))
        truth.append(masks.true_labels(i)[0][rows][:, cols].reshape(-1))
    x, pred, truth = np.concatenate(x), np.concatenate(pred), np.concatenate(truth)
    known, unknown = pred > 0, (pred == 0) & (truth > 0)
    classes = np.unique(pred[known])
    centroids = np.stack([x[known & (pred == c)].mean(0) for c in classes])
    guess = classes[((x[unknown][:, None] - centroids[None]) ** 2).sum(-1).argmin(1)]
    acc = (guess == truth[unknown]).mean()
    assert unknown.sum() > 100
    assert 3.0 / len(classes) < acc < 0.99, acc


def test_feature_instance_offsets_repeat_across_frames():
    config = toy_config({"perception.simulated.feature_noise": 0.0})
    scene = toy_scene(config)
    feats = OracleFeatures(scene, config)
    a, b = feats(None, 0, "a"), feats(None, 0, "a")
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(feats.offsets(np.array([3, 5]))[0], feats.offsets(np.array([3]))[0])
    assert a.shape == (9, 12, 384) and a.dtype == np.float32
