"""The paper's comparison methods on hand-made inputs: Panoptic Lifting's per-frame Hungarian
matching, the supervised-contrastive loss and HDBSCAN clustering of Contrastive Lift, the
gt_boxes reference, and the label-ablation switches (class vote, feature propagation)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panrecon_jax.association import contrastive, gt_boxes, linear_assignment, matching
from panrecon_jax.config import load_config
from panrecon_jax.field import heads, losses
from panrecon_jax.perception.labels import FrameLabels
from panrecon_jax.train.step import matched_instance_targets
from tests.conftest import REPO


def _labels(instance, classes, semantic=None):
    inst = np.asarray(instance, np.uint16)
    cls = np.asarray(classes, np.int32)
    sem = cls[inst] if semantic is None else semantic
    return FrameLabels(semantic=sem, instance=inst, instance_class=cls,
                       instance_score=np.where(np.arange(cls.size) > 0, 0.9, 0.0))


THING = np.array([False, False, True, True])  # 0 void, 1 wall (stuff), 2 chair, 3 table


def test_hungarian_slots_one_to_one_per_frame():
    # frame 0: masks prefer slots 2 and 2 (clash) -> 2 and the runner-up 3; frame 1 reuses 2
    cost = -np.array([[0.0, 0.1, 0.8, 0.1],
                      [0.0, 0.1, 0.5, 0.4],
                      [0.0, 0.0, 0.9, 0.1],
                      [0.0, 0.0, 0.0, 0.0]])
    slots = linear_assignment.hungarian_slots(cost, np.array([0, 0, 1, 0]),
                                              np.array([True, True, True, False]))
    assert slots.tolist() == [2, 3, 2, -1]


def test_matched_targets_follow_the_predictions():
    # 6 rays: frame 0 masks 1 (rays 0-1) and 2 (rays 2-3); ray 4 stuff; ray 5 unknown
    probs = np.full((6, 4), 0.05, np.float32)
    probs[0:2, 3] = 0.9  # mask 1 predicted as slot 3
    probs[2:4, 1] = 0.9  # mask 2 predicted as slot 1
    sem = jnp.array([2, 2, 3, 3, 1, 0])
    inst = jnp.array([1, 1, 2, 2, 0, 0])
    frame = jnp.zeros(6, jnp.int32)
    slot, mask = matched_instance_targets(jnp.asarray(probs), sem, inst, frame,
                                          jnp.asarray(THING))
    assert np.asarray(slot).tolist() == [3, 3, 1, 1, 0, 0]
    assert np.asarray(mask).tolist() == [True, True, True, True, True, False]
    # the same per-frame id in another frame is another mask, matched on its own
    probs2 = probs.copy()
    probs2[2:4] = 0.05
    probs2[2:4, 3] = 0.9
    slot, _ = matched_instance_targets(jnp.asarray(probs2), sem, jnp.array([1, 1, 1, 1, 0, 0]),
                                       jnp.array([0, 0, 1, 1, 0, 0]), jnp.asarray(THING))
    assert np.asarray(slot).tolist()[:4] == [3, 3, 3, 3]


def test_per_frame_labels_keep_perception_ids_and_classes():
    inst = np.array([[1, 1, 2], [0, 3, 3]])
    sem = np.array([[2, 2, 3], [1, 1, 1]], np.uint16)  # mask 3 is a stuff mask (class 1)
    out, ignore, top = linear_assignment.per_frame_labels(
        [_labels(inst, [0, 2, 3, 1], semantic=sem)], THING)
    assert top == 3
    assert out[0].instance.tolist() == [[1, 1, 2], [0, 0, 0]]
    assert out[0].semantic.tolist() == sem.tolist()
    assert not ignore[0].any()


def test_slot_classes_majority_of_semantic_head():
    sem = np.eye(4)[[2, 2, 3, 3, 1]]  # vertices: chair, chair, table, table, wall
    ins = np.eye(5)[[4, 4, 4, 2, 4]]  # slot 4 holds 2 chairs + 1 table (+ a wall vertex)
    assert linear_assignment.slot_classes(sem, ins, THING).tolist() == [0, 0, 3, 0, 2]


def test_contrastive_loss_prefers_separated_masks():
    frame = jnp.array([0, 0, 0, 0, 1, 1])
    mid = jnp.array([1, 1, 2, 2, 65537, 65537])
    mask = jnp.ones(6, bool)
    a, b = [1.0, 0.0], [0.0, 1.0]
    good = jnp.array([a, a, b, b, a, a])
    bad = jnp.array([a, b, a, b, a, b])
    kw = dict(mask_id=mid, frame=frame, mask=mask, temperature=0.1)
    lg = float(losses.contrastive_mask_loss(embedding=good, **kw))
    lb = float(losses.contrastive_mask_loss(embedding=bad, **kw))
    assert lg < lb
    # frame 0's anchors: one positive at cos 1, two negatives at cos 0 (temperature 0.1);
    # frame 1's single mask has no negative: its anchors' loss is log 1 = 0
    assert lg == pytest.approx(4 * np.log1p(2 * np.exp(-10.0)) / 6, abs=2e-6)  # float32
    # bad: every frame-0 anchor's positive sits at cos 0 and one negative at cos 1
    assert lb == pytest.approx(4 * np.log(2 + np.exp(10.0)) / 6, rel=1e-3)
    # rays of different frames never interact: moving frame 1 leaves frame 0's terms alone
    moved = good.at[4:].set(jnp.array([b, b]))
    assert float(losses.contrastive_mask_loss(embedding=moved, **kw)) == pytest.approx(lg)
    assert float(losses.contrastive_mask_loss(embedding=good, mask_id=mid, frame=frame,
                                              mask=jnp.zeros(6, bool), temperature=0.1)) == 0.0


def test_hdbscan_clusters_and_folded_head():
    rng = np.random.default_rng(0)
    dirs = np.eye(6)[:3] * 4.0  # three instances' embeddings
    emb = np.concatenate([d + 0.2 * rng.standard_normal((60, 6)) for d in dirs]
                         + [rng.standard_normal((30, 6))])  # + stuff vertices
    sem = np.r_[np.full(60, 2), np.full(60, 2), np.full(60, 3), np.full(30, 1)]
    centres, cls = contrastive.cluster_embeddings(emb, sem, THING, min_cluster_share=0.1,
                                                  max_points=10_000, seed=0)
    assert centres.shape == (3, 6)
    assert sorted(cls[1:].tolist()) == [2, 2, 3]
    # the folded head's argmax is the nearest centre of the original embedding
    head = heads.mlp_init(jax.random.PRNGKey(0), (5, 8, 6))
    x = rng.standard_normal((40, 5)).astype(np.float32)
    e = np.asarray(heads.mlp_apply(head, jnp.asarray(x), jnp.tanh))
    folded = contrastive.fold_centres(head, centres)
    scores = np.asarray(heads.mlp_apply(folded, jnp.asarray(x), jnp.tanh))
    assert scores.shape == (40, 4)
    near = np.argmax(contrastive.unit(e) @ centres.T, 1) + 1
    assert (np.argmax(scores, 1) == near).all()


def test_gt_boxes_assign_masks_by_depth_points():
    # a 4x4 frame at the origin looking down +z; the left half of the image lies in box 0,
    # the right half in box 1 (boxes split at x = 0)
    K = np.array([[4.0, 0, 1.5], [0, 4.0, 1.5], [0, 0, 1]])
    depth = np.full((1, 4, 4), 2.0, np.float32)
    inst = np.array([[1, 1, 2, 2]] * 4)
    boxes = np.array([[[-5, -5, 0], [0, 5, 5]], [[0, -5, 0], [5, 5, 5]]], float)
    lab = _labels(inst, [0, 2, 3])
    with pytest.warns(UserWarning, match="REFERENCE"):
        mf, ml, mc, ms, mi = gt_boxes.assign_masks(K[None], np.eye(4)[None], depth, [lab],
                                                   THING, boxes, min_share=0.5)
    assert ml.tolist() == [1, 2] and mi.tolist() == [1, 2] and mc.tolist() == [2, 3]
    with pytest.warns(UserWarning):  # no box holds a mask that sits in front of them
        *_, mi = gt_boxes.assign_masks(K[None], np.eye(4)[None], depth, [lab], THING,
                                       boxes + np.array([0, 0, 3.0]), min_share=0.5)
    assert mi.tolist() == [0, 0]
    v = np.array([[0, 0, 0], [1, 2, 3], [5, 5, 5], [9, 9, 9.0]])
    ids, b = gt_boxes.instance_boxes(v, np.array([4, 4, 7, 7]), np.array([1, 1, 1, 0], bool))
    assert ids.tolist() == [4, 7] and b[0].tolist() == [[0, 0, 0], [1, 2, 3]]
    assert b[1].tolist() == [[5, 5, 5], [5, 5, 5]]


def test_class_vote_off_keeps_perception_classes():
    lab = _labels(np.array([[1, 1], [0, 0]]), [0, 2],
                  semantic=np.array([[2, 2], [1, 1]], np.uint16))
    args = ([lab], np.array([0]), np.array([1]), np.array([1]), np.array([0.9]),
            np.array([0, 3]))  # the vote says the instance is a table (3)
    on, _ = matching.relabel_frames(*args)
    off, _ = matching.relabel_frames(*args, class_vote=False)
    assert on[0].semantic.tolist() == [[3, 3], [1, 1]]
    assert off[0].semantic.tolist() == [[2, 2], [1, 1]]
    assert off[0].instance.tolist() == on[0].instance.tolist() == [[1, 1], [0, 0]]


def test_feature_propagation_switch():
    from panrecon_jax.field.model import FieldSpec
    from panrecon_jax.train.step import StepSpec

    c = load_config(str(REPO / "configs" / "smoke.py"))
    on = StepSpec.from_config(c, 2)
    c.field.feature_propagation = False
    off = StepSpec.from_config(c, 2)
    assert dict(on.weights)["feature"] > 0 and dict(off.weights)["feature"] == 0.0
    assert FieldSpec.from_config(c.field).semantic_feature_grad == 1.0
    c.association.method = "linear_assignment"
    assert StepSpec.from_config(c, 2).instance_loss == "linear_assignment"


def test_associate_dispatch_gt_boxes_reidentifies_and_per_frame_passes_on():
    import assoc_scenes as sc
    from panrecon_jax.association.associate import associate

    cfg = load_config(str(REPO / "configs" / "smoke.py")).association
    parts = sc.box_parts([(0.0, 0.0, 0.2)], [(0.25, 0.25, 0.2)], [sc.CHAIR])
    c2w = np.concatenate([sc.orbit(4, span_deg=30),  # the box, then away, then back
                          sc.orbit(4, start_deg=40, span_deg=30, target=(1.4, 1.4, 0.0)),
                          sc.orbit(4, start_deg=100, span_deg=30)])
    mesh, K, depth, sem, inst = sc.render(parts, c2w)
    labels = sc.gt_labels(sem, inst, np.random.default_rng(0))
    ref = cfg.copy_and_resolve_references()
    ref.method = "gt_boxes"
    with pytest.raises(ValueError, match="gt_boxes"):
        associate(mesh, K, c2w, depth, labels, sc.CLASSES, ref)
    box = np.array([[[-0.25, -0.25, 0.0], [0.25, 0.25, 0.4]]])
    with pytest.warns(UserWarning, match="REFERENCE"):
        res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, ref, gt_boxes_of=box)
    assert res.method == "gt_boxes" and res.num_instances == 1  # the tracker makes 2 here
    assert set(np.unique(res.associated[0].instance)) == set(np.unique(
        res.associated[11].instance)) == {0, 1}
    assert (res.vertex_instance == 1).any()
    la = cfg.copy_and_resolve_references()
    la.method = "linear_assignment"
    per = associate(mesh, K, c2w, depth, labels, sc.CLASSES, la)
    for a, b in zip(per.associated, labels):
        assert (a.instance == b.instance).all() and (a.semantic == b.semantic).all()
    assert not per.vertex_instance.any()


@pytest.mark.slow  # two stage-2 compiles: ~45 s of CPU
@pytest.mark.parametrize("method", ["linear_assignment", "contrastive"])
def test_per_frame_instance_losses_train_in_the_jitted_step(method):
    """The Hungarian matching (pure_callback) and the contrastive loss inside the jitted,
    differentiated step: finite, decreasing, and moving the instance head."""
    from panrecon_jax.config import class_registry
    from panrecon_jax.train import step as step_mod
    from tests.test_train import box_room, fresh_state, make_config, with_labels

    config = make_config(**{f"train.weights.{k}": 0.0
                            for k in ("depth", "sdf_near", "sdf_far", "eikonal", "color")},
                         **{"field.sampling.n_importance": 0, "association.method": method})
    registry = class_registry(config)
    data, norm = box_room()
    dev = with_labels(data, registry).to_device(norm, thing_mask=registry.thing_mask(),
                                                num_instances=32)
    state = fresh_state(config, stage=2)
    before = jax.device_get(state.params["instance"][-1]["w"])
    fn = step_mod.make_train_step(config, stage=2)
    inst = []
    for _ in range(15):
        state, m = fn(state, dev)
        inst.append(float(m["instance"]))
    assert np.isfinite(inst).all() and inst[-1] < inst[0]
    assert not np.array_equal(before, jax.device_get(state.params["instance"][-1]["w"]))
