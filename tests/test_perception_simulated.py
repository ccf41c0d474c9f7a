"""The simulated Grounded-SAM and DINOv2: calibration, failure modes, seeding, propagation."""

from __future__ import annotations

import numpy as np
import pytest

from panrecon_jax.config import class_registry, load_config
from panrecon_jax.perception.features import feature_grid
from panrecon_jax.perception.label_prep import prepare_labels
from panrecon_jax.perception.quality import frame_quality
from panrecon_jax.perception.simulated_features import OracleFeatures, class_embeddings
from panrecon_jax.perception.simulated_masks import (PRESETS, DetectorDraws, FrameView,
                                                     SimulatedMasks, resolve_params,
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
    base, scene = room
    scores = {}
    for preset in PRESETS:
        config = base.copy_and_resolve_references()  # the module fixture stays untouched
        config.perception.simulated.preset = preset
        model = SimulatedMasks(scene, config)
        idx = range(scene.num_frames)
        truth = [model.true_labels(i) for i in idx]
        q = frame_quality(labels_of(model, scene, idx), [t[0] for t in truth],
                          [t[1] for t in truth], model.registry)
        scores[preset] = q["miou"]
        lo, hi = TARGETS[preset]
        assert lo <= q["miou"] <= hi, (preset, q)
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
                  false_pos=0.0, bleed=0.0, persistence=0.5)
    found = np.zeros(4)
    trials = 150
    for seed in range(trials):
        dets = simulate_detections(sem, inst, registry, params,
                                   DetectorDraws(seed, registry.num_classes), 0)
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
    params = dict(PRESETS["easy"], confusion=1.0, false_pos=0.0, persistence=0.5)
    names = set()
    for seed in range(20):
        for d in simulate_detections(sem, inst, registry, params,
                                     DetectorDraws(seed, registry.num_classes), 0):
            if registry.classes[d.class_id - 1].thing:
                names.add(registry.names[d.class_id - 1])
    assert names <= {"sofa", "plant"} and names  # chair -> sofa, lamp -> plant


def test_config_knobs_override_the_preset():
    config = toy_config({"perception.simulated.preset": "hard",
                         "perception.simulated.confusion": 0.0})
    params = resolve_params(config.perception.simulated)
    assert params["confusion"] == 0.0
    assert params["stuff_miss"] == PRESETS["hard"]["stuff_miss"]
    assert params["persistence"] == config.perception.simulated.persistence
    config.perception.simulated.persistence = 1.5
    with pytest.raises(ValueError, match="persistence must be in"):
        resolve_params(config.perception.simulated)
    config.perception.simulated.persistence = 0.5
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


# ---- persistence: errors per object, scores from belief only ------------------------------
def object_grid(registry, name: str, n: int = 12, hw=(60, 120)):
    """A wall with n separate same-class things (GT ids 1..n) on a grid; (sem, inst)."""
    sem = np.full(hw, registry.id_of("wall"), np.int64)
    inst = np.zeros_like(sem)
    for k in range(n):
        y, x = 4 + 28 * (k // 6), 4 + 19 * (k % 6)
        sem[y:y + 22, x:x + 14], inst[y:y + 22, x:x + 14] = registry.id_of(name), k + 1
    return sem, inst


def per_object_views(registry, sem, inst, params, *, frames=40, seeds=range(4)):
    """{(seed, GT id): [detected class or 0 for missed, per frame]} over `frames` frames."""
    out = {}
    for seed in seeds:
        draws = DetectorDraws(seed, registry.num_classes)
        for f in range(frames):
            seen = {}
            for d in simulate_detections(sem, inst, registry, params, draws, f):
                hits = np.bincount(inst[d.mask], minlength=inst.max() + 1)
                if hits[1:].any():
                    seen[int(hits[1:].argmax()) + 1] = d.class_id
            for k in range(1, inst.max() + 1):
                out.setdefault((seed, k), []).append(seen.get(k, 0))
    return out


QUIET = dict(stuff_miss=0.0, miss_base=0.0, miss_small=0.0, miss_border=0.0, miss_far=0.0,
             miss_occluded=0.0, confusion=0.0, bleed=0.0, boundary_px=0.0, jagged=0.0,
             over_seg=0.0, under_seg=0.0, false_pos=0.0)


def quiet(**knobs):
    """The realistic preset with every failure mode off except `knobs`."""
    return {**PRESETS["realistic"], **QUIET, **knobs}


@pytest.mark.parametrize("persistence", [0.0, 1.0])
def test_confusion_persists_per_object_at_1_and_is_independent_at_0(persistence):
    registry = class_registry(toy_config())
    cabinet = registry.id_of("cabinet")  # two look-alikes: table, box
    sem, inst = object_grid(registry, "cabinet")
    params = quiet(confusion=0.3, persistence=persistence)
    views = per_object_views(registry, sem, inst, params)
    wrong_share, same_wrong = [], []
    for classes in views.values():
        classes = np.array(classes)
        assert (classes > 0).all()  # nothing is missed with the miss knobs at 0
        wrong = classes[classes != cabinet]
        wrong_share.append(wrong.size / classes.size)
        if wrong.size:
            same_wrong.append(np.bincount(wrong).max() / classes.size)
    rate = np.mean(wrong_share)
    assert abs(rate - 0.3) < 0.1, rate  # the marginal rate stays the knob's
    if persistence == 1.0:  # a confused object is the same wrong class in every view
        assert min(same_wrong) == 1.0 and len(same_wrong) < 0.5 * len(views), same_wrong
    else:  # every object is confused now and then, as one or the other look-alike
        assert len(same_wrong) == len(views) and np.mean(same_wrong) < 0.25, same_wrong


@pytest.mark.parametrize("persistence", [0.0, 1.0])
def test_misses_persist_per_object(persistence):
    registry = class_registry(toy_config())
    sem, inst = object_grid(registry, "chair")
    params = quiet(miss_base=0.3, persistence=persistence)
    missed = np.array([np.mean(np.array(c) == 0) for c in per_object_views(
        registry, sem, inst, params).values()])
    assert abs(missed.mean() - 0.3) < 0.1, missed.mean()
    if persistence == 1.0:  # missed in all views or in none
        assert set(np.unique(missed)) <= {0.0, 1.0}, missed
    else:
        assert ((missed > 0.05) & (missed < 0.7)).mean() > 0.9, missed


def test_a_merged_pair_is_merged_in_every_view_at_persistence_1():
    registry = class_registry(toy_config())
    sem = np.full((60, 120), registry.id_of("floor"), np.int64)
    inst = np.zeros_like(sem)
    for k in range(6):  # six touching pairs of chairs: ids (2k + 1, 2k + 2)
        x = 4 + 19 * k
        for j, (y0, y1) in enumerate(((4, 20), (20, 36))):
            sem[y0:y1, x:x + 14], inst[y0:y1, x:x + 14] = registry.id_of("chair"), 2 * k + j + 1
    params = quiet(under_seg=0.5, persistence=1.0)
    pairs_merged = 0
    for seed in range(3):
        draws = DetectorDraws(seed, registry.num_classes)
        merged = []
        for f in range(10):
            dets = simulate_detections(sem, inst, registry, params, draws, f)
            merged.append(sorted(tuple(np.unique(inst[d.mask & (inst > 0)])) for d in dets))
        assert all(m == merged[0] for m in merged), (seed, merged)  # the same pairs each time
        pairs_merged += sum(len(g) == 2 for g in merged[0])
    assert 3 <= pairs_merged <= 15, pairs_merged  # of 18 pairs at rate 0.5


def test_scores_are_independent_of_mask_quality_and_class_correctness():
    """A score is the object's belief and the emitted mask's size: no GT quality, no class check.

    Switching confusion on changes classes only, so scores stay identical; with boundary
    noise and bleed every score is belief_score of the object's draws and the EMITTED mask's
    area and border cut, so nothing about the true region (its IoU with the mask) enters.
    """
    from panrecon_jax.perception.simulated_masks import (THING, _FrameDraw, _touches_border,
                                                         belief_score)

    registry = class_registry(toy_config())
    sem, inst = object_grid(registry, "cabinet")
    clean = quiet(score_noise=0.6, persistence=0.5)
    confused = dict(clean, confusion=1.0)
    noisy = dict(confused, boundary_px=4.0, jagged=0.5, bleed=1.0)
    wrong_scores, checked = [], 0
    for f in range(5):
        by_object = []
        for params in (clean, confused, noisy):
            draws = DetectorDraws(0, registry.num_classes)
            scores = {}
            for d in simulate_detections(sem, inst, registry, params, draws, f):
                thing = registry.classes[d.class_id - 1].thing
                k = int(np.bincount(inst[d.mask], minlength=2)[1:].argmax()) + 1 if thing else 0
                scores[k] = d.score
                if params is not clean and d.class_id != registry.id_of("cabinet"):
                    wrong_scores.append(d.score)
                if params is noisy and thing:  # recompute it from the emitted mask alone
                    key = (THING, k)
                    draw = _FrameDraw(draws.habit(key), draws.frame(f, key),
                                      params["persistence"])
                    expect = belief_score(draw.confidence, draw.noise, d.mask.mean(),
                                          _touches_border(d.mask), params["score_noise"])
                    assert d.score == pytest.approx(expect, abs=1e-12)
                    checked += 1
            by_object.append(scores)
        assert by_object[0] == by_object[1]  # a wrong class does not change a score
    assert max(wrong_scores) > 0.8  # confidently wrong classes happen
    assert checked > 0


def test_persistence_0_ignores_the_object_habits():
    """At persistence 0 a frame depends on its own draws only; at 1 on the habits."""
    config = toy_config()
    scene = toy_scene(config)
    model = SimulatedMasks(scene, config)
    sem, inst = model.true_labels(1)

    class OtherHabits(DetectorDraws):
        def habit(self, key):
            return DetectorDraws(99, self.num_classes).habit(key)

    for persistence, same in ((0.0, True), (1.0, False)):
        params = dict(model.params, persistence=persistence)
        a, b = (simulate_detections(sem, inst, model.registry, params,
                                    cls(0, model.registry.num_classes), 1)
                for cls in (DetectorDraws, OtherHabits))
        equal = len(a) == len(b) and all(
            (x.mask == y.mask).all() and x.class_id == y.class_id and x.score == y.score
            for x, y in zip(a, b))
        assert equal == same, persistence


def test_footprints_bound_the_visible_pixels_and_see_occlusion(room):
    config, scene = room
    model = SimulatedMasks(scene, config)
    ratios = []
    for i in range(0, scene.num_frames, 3):
        _, inst = model.true_labels(i)
        view = model.view(i, inst)
        for k, foot in view.footprint.items():
            ratios.append((inst == k).sum() / max(foot, 1))
    ratios = np.array(ratios)
    assert np.mean(ratios <= 1.05) > 0.95, np.percentile(ratios, [50, 95, 99])
    assert np.mean(ratios < 0.6) > 0.1  # some objects are partly hidden


def test_occluded_and_far_things_are_missed_more():
    registry = class_registry(toy_config())
    sem, inst = object_grid(registry, "chair", n=2)
    params = quiet(miss_far=0.4, miss_occluded=0.5,
                  persistence=0.5)
    depth = np.ones(sem.shape, np.float32)
    depth[inst == 2] = 8.0  # object 2 is far
    found = np.zeros((2, 3))
    for seed in range(60):
        draws = DetectorDraws(seed, registry.num_classes)
        for v, foot in enumerate(({1: 308, 2: 308}, {1: 1232, 2: 308})):  # 1: 25% visible
            dets = simulate_detections(sem, inst, registry, params, draws, 0,
                                       FrameView(depth, foot))
            for d in dets:
                found[v, int(np.bincount(inst[d.mask]).argmax())] += 1
    near_whole, far, near_hidden = found[0, 1], found[0, 2], found[1, 1]
    assert near_whole > far and near_whole > near_hidden + 10, found


@pytest.mark.parametrize("persistence", [0.0, 1.0])
def test_false_positives_persist_in_the_world(room, persistence):
    """At persistence 1 hallucinations come back at the same world place; at 0 they don't."""
    from panrecon_jax.data import camera
    config, scene = room
    config = config.copy_and_resolve_references()
    for knob, value in quiet(false_pos=1.5).items():
        if knob in ("stuff_miss", "confusion", "over_seg", "under_seg", "bleed", "boundary_px",
                    "jagged", "false_pos") or knob.startswith("miss_"):
            config.perception.simulated[knob] = value
    config.perception.simulated.persistence = persistence
    model = SimulatedMasks(scene, config)
    thing = model.registry.thing_mask()
    places = []  # (frame, world point) of each false positive
    for i in range(scene.num_frames):
        _, inst = model.true_labels(i)
        depth = scene.eval_depth(i)
        for d in model(None, i, scene.names[i]):
            on = d.mask & (depth > 0)
            if thing[d.class_id] and on.any() and (inst[d.mask] == 0).mean() > 0.9:
                v, u = np.nonzero(on)
                pts = camera.camera_dirs(scene.K[i], np.stack([u, v], 1)) * depth[v, u][:, None]
                world = pts @ scene.eval_c2w[i][:3, :3].T + scene.eval_c2w[i][:3, 3]
                places.append((i, np.median(world, 0)))
    assert len(places) > 10
    frames = np.array([f for f, _ in places])
    pts = np.stack([x for _, x in places])
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    dist[frames[:, None] == frames[None]] = np.inf
    revisited = (dist.min(1) < 0.3).mean()
    if persistence == 1.0:
        assert revisited > 0.8, revisited
    else:
        assert revisited < 0.5, revisited


@pytest.mark.parametrize("persistence", [0.0, 1.0])
def test_a_bleeding_mask_spills_into_the_same_class_in_every_view(persistence):
    registry = class_registry(toy_config())
    sem, inst = object_grid(registry, "chair")
    # wall above row 30, floor below: both lie within a bleed's reach of the second row
    # of chairs (ids 7-12, rows 32-54)
    sem[30:] = np.where(inst[30:] > 0, sem[30:], registry.id_of("floor"))
    params = quiet(bleed=0.5, persistence=persistence)
    into = {}  # (seed, GT id) -> classes bled into, per frame
    for seed in range(4):
        draws = DetectorDraws(seed, registry.num_classes)
        for f in range(20):
            for d in simulate_detections(sem, inst, registry, params, draws, f):
                if d.class_id != registry.id_of("chair"):
                    continue
                k = int(np.bincount(inst[d.mask & (inst > 0)]).argmax())
                spilled = np.unique(sem[d.mask & (inst == 0)])
                into.setdefault((seed, k), set()).update(spilled.tolist())
    both = np.mean([len(v) == 2 for (_, k), v in into.items() if k > 6])
    if persistence == 1.0:  # one background per object
        assert all(len(v) <= 1 for v in into.values()), into
    else:  # in some views the floor, in others the wall
        assert both > 0.5, into


def test_frame_coverage_scores_each_gt_thing_per_frame_by_its_best_mask():
    """A chair found exactly in both frames, a second chair missed in one and found at twice
    its area in the other: mCov pools the four instance-frames (1, 1, 0, 0.5)."""
    from panrecon_jax.data.classes import ClassRegistry
    from panrecon_jax.perception.labels import FrameLabels

    registry = ClassRegistry.from_specs(["wall|wall|stuff", "chair|chair|thing"])
    wall, chair = registry.id_of("wall"), registry.id_of("chair")
    gs = np.full((8, 8), wall, np.int64)
    gi = np.zeros((8, 8), np.int64)
    gs[0:2, 0:2], gi[0:2, 0:2] = chair, 7
    gs[5:7, 5:7], gi[5:7, 5:7] = chair, 9
    gi[4:6, 0:4] = 3  # a stuff instance id on the wall: not a thing, not scored

    def frame(boxes):
        sem = np.full((8, 8), wall, np.uint16)
        inst = np.zeros((8, 8), np.uint16)
        for k, (r0, r1, c0, c1) in enumerate(boxes, start=1):
            sem[r0:r1, c0:c1], inst[r0:r1, c0:c1] = chair, k
        n = len(boxes)
        return FrameLabels(sem, inst, np.r_[0, [chair] * n].astype(np.int32),
                           np.r_[0.0, [0.9] * n].astype(np.float32))

    labels = [frame([(0, 2, 0, 2)]), frame([(0, 2, 0, 2), (5, 7, 3, 7)])]
    q = frame_quality(labels, [gs, gs], [gi, gi], registry)
    assert q["mcov"] == pytest.approx((1 + 1 + 0 + 0.5) / 4)
    assert q["mcov_class"] == {chair: pytest.approx(0.625)}
