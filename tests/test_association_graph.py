"""The vote graph: sparse votes against a loop over the definitions, and known-answer scenes."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

import assoc_scenes as sc
from panrecon_jax.association import associate, graph, matching, visibility
from panrecon_jax.config import load_config
from panrecon_jax.perception.labels import FrameLabels

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cfg():
    return load_config(str(REPO / "configs" / "smoke.py")).association


def _random_observations(rng, s=14, f=6):
    """Frames see random nodes; 1-3 masks per frame take random, disjoint shares of them."""
    mask_frame, hit_mask, hit_node, hit_count = [], [], [], []
    vis_frame, vis_node, vis_area, vis_lab = [], [], [], []
    q = 0
    for fr in range(f):
        nodes = np.flatnonzero(rng.random(s) < 0.7)
        area = rng.integers(5, 40, nodes.size)
        m = int(rng.integers(1, 4))
        share = rng.dirichlet(np.ones(m + 1) * 0.4, nodes.size)  # last column: no mask
        counts = np.floor(share[:, :m] * area[:, None]).astype(np.int64)
        for j in range(m):
            nz = counts[:, j] > 0
            hit_mask += [q + j] * int(nz.sum())
            hit_node += nodes[nz].tolist()
            hit_count += counts[nz, j].tolist()
        mask_frame += [fr] * m
        q += m
        vis_frame += [fr] * nodes.size
        vis_node += nodes.tolist()
        vis_area += area.tolist()
        vis_lab += rng.integers(0, area + 1).tolist()
    a = lambda x: np.asarray(x, np.int64)  # noqa: E731
    return graph.Observations(
        num_nodes=s, num_frames=f, mask_frame=a(mask_frame), mask_local=a(mask_frame) * 0 + 1,
        mask_class=a(mask_frame) * 0 + 3, mask_score=np.ones(q), hit_mask=a(hit_mask),
        hit_node=a(hit_node), hit_count=a(hit_count), vis_frame=a(vis_frame),
        vis_node=a(vis_node), vis_area=a(vis_area), vis_labelled=a(vis_lab),
        node_semantic=np.zeros((s, 4), np.int64))


def _reference_votes(obs, thr, min_lab, out_max):
    """The module docstring's rules, one mask at a time with Python sets."""
    pos, neg = {}, {}
    area = {(f, n): a for f, n, a in zip(obs.vis_frame, obs.vis_node, obs.vis_area)}
    lab = {(f, n): l >= min_lab * a for f, n, a, l in
           zip(obs.vis_frame, obs.vis_node, obs.vis_area, obs.vis_labelled)}
    for q in range(obs.mask_frame.size):
        f = obs.mask_frame[q]
        rows = obs.hit_mask == q
        nodes, cnt = obs.hit_node[rows], obs.hit_count[rows]
        if nodes.size == 0:
            continue
        u = cnt / np.array([area[(f, n)] for n in nodes])
        best = max(range(nodes.size), key=lambda i: (u[i], cnt[i], -nodes[i]))
        c = nodes[best]
        members = set(nodes[u > thr].tolist())
        for k in members - {c}:
            e = (min(k, c), max(k, c))
            pos[e] = pos.get(e, 0) + 1
        outside = ({n for (ff, n), ok in lab.items() if ff == f and ok}
                   - set(nodes[u > out_max].tolist()))
        for a_, b_ in itertools.product(members, outside):
            e = (min(a_, b_), max(a_, b_))
            neg[e] = neg.get(e, 0) + 1
    return pos, neg


@pytest.mark.parametrize("seed,out_max", [(0, 0.0), (1, 0.0), (2, 0.1), (3, 0.2)])
def test_sparse_votes_equal_the_per_mask_definition(seed, out_max):
    obs = _random_observations(np.random.default_rng(seed))
    v = graph.vote(obs, overlap_threshold=0.3, negative_min_labelled=0.5,
                   outside_max_overlap=out_max)
    pos, neg = _reference_votes(obs, 0.3, 0.5, out_max)
    got = {(a, b): (p, n) for a, b, p, n in zip(v.edge_a, v.edge_b, v.positive, v.negative)}
    assert set(got) == set(pos) and len(pos) > 0
    assert any(n > 0 for _, n in got.values())
    for e, (p, n) in got.items():
        assert (p, n) == (pos[e], neg.get(e, 0)), e


def test_compact_labels_orders_by_size_and_drops_small():
    out = graph.compact_labels(np.array([5, 5, -1, 2, 7, 7, 7, 2]), min_size=2)
    np.testing.assert_array_equal(out, [2, 2, 0, 3, 1, 1, 1, 3])
    out = graph.compact_labels(np.array([5, 5, 2, 7, 7, 7]), min_size=3)
    np.testing.assert_array_equal(out, [0, 0, 0, 1, 1, 1])


def test_hungarian_is_one_to_one_and_respects_the_threshold():
    frame = np.zeros(4, np.int64)
    row, col = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
    keep = matching.assign_per_frame(frame, row, col, np.array([0.9, 0.8, 0.85, 0.1]),
                                     min_iou=0.25)
    np.testing.assert_array_equal(keep, [False, True, True, False])  # 0.8 + 0.85 > 0.9 + 0.1


# ---------------------------------------------------------------- known-answer scenes
TWO_BOXES = dict(centers=[(-0.3, 0.0, 0.2), (0.3, 0.0, 0.2)], halves=[(0.25, 0.25, 0.2)] * 2,
                 classes=[sc.CHAIR, sc.TABLE])


@pytest.fixture(scope="module")
def two_boxes():
    parts = sc.box_parts(**TWO_BOXES)
    c2w = sc.orbit(12)
    return (c2w,) + sc.render(parts, c2w)


def _dominant(pred, gt, g):
    ids, cnt = np.unique(pred[gt == g], return_counts=True)
    return ids[np.argmax(cnt)], cnt.max() / cnt.sum()


def _check_two_boxes(res, mesh, K, c2w, depth):
    """Seen vertices of each box carry one id of their own; the floor carries none."""
    seen = sc.seen_once(mesh, K, c2w, depth)
    gt = np.where(seen, mesh.vertex_attributes["instance"], -1)
    (a, pa), (b, pb) = _dominant(res.vertex_instance, gt, 1), _dominant(res.vertex_instance, gt, 2)
    assert a > 0 and b > 0 and a != b
    assert pa > 0.9 and pb > 0.9
    assert (res.vertex_instance[gt == 0] == 0).mean() > 0.97
    assert res.num_instances == 2
    return a, b


def test_two_boxes_side_by_side_are_two_instances(two_boxes, cfg):
    c2w, mesh, K, depth, sem, inst = two_boxes
    labels = sc.gt_labels(sem, inst, np.random.default_rng(0))
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    a, b = _check_two_boxes(res, mesh, K, c2w, depth)
    assert res.instance_class[a] == sc.CHAIR and res.instance_class[b] == sc.TABLE
    floor = mesh.vertex_attributes["semantic"] == sc.FLOOR
    assert (res.vertex_class[floor] == sc.FLOOR).mean() > 0.97
    # Every frame's masks took the global id of their box.
    for f, lab in enumerate(res.associated):
        for g, want in ((1, a), (2, b)):
            px = inst[f] == g
            if px.sum() > 20:
                assert (lab.instance[px] == want).mean() > 0.95
        assert not res.instance_ignore[f].any()


@pytest.mark.parametrize("merged", [(5,), (2, 5, 9)])
def test_masks_covering_both_in_some_frames_do_not_join_the_boxes(two_boxes, cfg, merged):
    c2w, mesh, K, depth, sem, inst = two_boxes
    labels = sc.gt_labels(sem, inst, np.random.default_rng(1), merge={f: (1, 2) for f in merged})
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    gt = mesh.vertex_attributes["instance"]
    _check_two_boxes(res, mesh, K, c2w, depth)
    # The merged frames did vote for edges across the boxes; the other frames' -1s cut them.
    node_gt = np.array([np.bincount(gt[res.segment == i]).argmax()
                        for i in range(res.superpoints.shape[0])])
    g = res.graph
    across = node_gt[g["edge_a"]] * node_gt[g["edge_b"]] == 2
    assert across.any() and (g["positive"][across] >= 1).all()
    assert (g["negative"][across] >= g["positive"][across]).all()
    if len(merged) > 1:  # +1s from 3 frames pass min_edge_votes: only the -1s separate them
        assert (g["positive"][across] >= cfg.min_edge_votes).any()
        no_neg = cfg.copy_and_resolve_references()
        no_neg.negative_min_labelled = 2.0  # nobody is labelled enough to vote -1
        no_neg.split_min_share = 0.0  # the graph alone
        assert associate(mesh, K, c2w, depth, labels, sc.CLASSES, no_neg).num_instances == 1
        # the merged instance is two pieces of surface 10 cm apart: the split gives them back
        no_neg.split_min_share = cfg.split_min_share
        res_split = associate(mesh, K, c2w, depth, labels, sc.CLASSES, no_neg)
        assert res_split.stats["parts_split_off"] == 1
        _check_two_boxes(res_split, mesh, K, c2w, depth)
        frame_ids = np.unique(np.concatenate([x.instance.ravel() for x in res_split.associated]))
        np.testing.assert_array_equal(frame_ids, [0, 1])  # the frames keep the merged id


def test_random_per_frame_ids_do_not_change_the_result(two_boxes, cfg):
    c2w, mesh, K, depth, sem, inst = two_boxes
    runs = [associate(mesh, K, c2w, depth, sc.gt_labels(sem, inst, np.random.default_rng(s)),
                      sc.CLASSES, cfg) for s in (3, 4)]
    np.testing.assert_array_equal(runs[0].vertex_instance, runs[1].vertex_instance)
    np.testing.assert_array_equal(runs[0].graph["positive"], runs[1].graph["positive"])


def test_a_misclassified_frame_is_corrected_by_the_vote(two_boxes, cfg):
    c2w, mesh, K, depth, sem, inst = two_boxes
    labels = sc.gt_labels(sem, inst, np.random.default_rng(2), relabel={3: (1, sc.BOX)})
    px = inst[3] == 1
    assert (labels[3].semantic[px] == sc.BOX).all()  # the raw label is wrong there
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    a, _ = _check_two_boxes(res, mesh, K, c2w, depth)
    assert res.instance_class[a] == sc.CHAIR
    assert (res.associated[3].semantic[px] == sc.CHAIR).mean() > 0.95
    assert (res.associated[3].semantic[~px] == labels[3].semantic[~px]).mean() > 0.99


def test_an_unmatched_mask_is_dropped_and_flagged(two_boxes, cfg):
    c2w, mesh, K, depth, sem, inst = two_boxes
    labels = sc.gt_labels(sem, inst, np.random.default_rng(5))
    lab = labels[7]
    blob = np.zeros_like(lab.instance, bool)
    blob[50:58, 2:10] = True  # a false positive on the floor, in one frame only
    assert (inst[7][blob] == 0).all() and (depth[7][blob] > 0).all()
    m = lab.num_instances + 1
    labels[7] = type(lab)(semantic=np.where(blob, sc.CHAIR, lab.semantic),
                          instance=np.where(blob, m, lab.instance),
                          instance_class=np.r_[lab.instance_class, sc.CHAIR],
                          instance_score=np.r_[lab.instance_score, 0.5])
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    _check_two_boxes(res, mesh, K, c2w, depth)
    assert res.instance_ignore[7][blob].all() and (res.associated[7].instance[blob] == 0).all()
    assert res.instance_ignore[7].sum() == blob.sum()


def test_an_object_seen_in_far_apart_frames_keeps_one_id(cfg):
    parts = sc.box_parts([(0.0, 0.0, 0.2)], [(0.25, 0.25, 0.2)], [sc.CHAIR])
    look = sc.orbit(4, span_deg=30)
    away = sc.orbit(4, start_deg=40, span_deg=30, target=(1.4, 1.4, 0.0))  # box off-view
    back = sc.orbit(4, start_deg=100, span_deg=30)
    c2w = np.concatenate([look, away, back])
    mesh, K, depth, sem, inst = sc.render(parts, c2w)
    assert (inst[4:8] == 0).all() and (inst[:4] > 0).any() and (inst[8:] > 0).any()
    labels = sc.gt_labels(sem, inst, np.random.default_rng(0))
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    assert res.num_instances == 1
    assert {int(x) for lab in res.associated for x in np.unique(lab.instance)} == {0, 1}
    tcfg = cfg.copy_and_resolve_references()
    tcfg.method = "tracking"
    trk = associate(mesh, K, c2w, depth, labels, sc.CLASSES, tcfg)
    first, last = np.unique(trk.associated[0].instance), np.unique(trk.associated[11].instance)
    assert trk.num_instances == 2 and set(first) != set(last)  # the tracker loses it


def test_bad_inputs_name_the_field(two_boxes, cfg):
    c2w, mesh, K, depth, sem, inst = two_boxes
    labels = sc.gt_labels(sem, inst, np.random.default_rng(0))
    with pytest.raises(ValueError, match="K must be"):
        associate(mesh, K[:3], c2w, depth, labels, sc.CLASSES, cfg)
    with pytest.raises(ValueError, match="depth has"):
        associate(mesh, K, c2w, depth[:3], labels, sc.CLASSES, cfg)
    bad = cfg.copy_and_resolve_references()
    bad.method = "dava"
    with pytest.raises(ValueError, match="method"):
        associate(mesh, K, c2w, depth, labels, sc.CLASSES, bad)


def test_node_vote_takes_the_majority_id_and_leaves_weak_nodes_out():
    a = lambda *x: np.asarray(x, np.int64)  # noqa: E731
    obs = graph.Observations(
        num_nodes=3, num_frames=2, mask_frame=a(0, 0, 1), mask_local=a(1, 2, 1),
        mask_class=a(3, 3, 3), mask_score=np.ones(3), hit_mask=a(0, 1, 2, 0),
        hit_node=a(0, 0, 0, 1), hit_count=a(5, 3, 3, 1), vis_frame=a(0, 1, 0, 0),
        vis_node=a(0, 0, 1, 2), vis_area=a(9, 4, 20, 7), vis_labelled=a(9, 3, 20, 7),
        node_semantic=np.zeros((3, 4), np.int64))
    mask_instance = a(1, 2, 1)  # masks 0 and 2 took id 1, mask 1 took id 2
    out = matching.vote_nodes(obs, mask_instance, min_share=0.2)
    np.testing.assert_array_equal(out, [1, 0, 0])  # node 0: 8 px of id 1 vs 3 of id 2


def test_node_vote_gives_a_node_to_stuff_where_stuff_pixels_outnumber_its_id():
    a = lambda *x: np.asarray(x, np.int64)  # noqa: E731
    # node 0: 8 px of id 1 and 10 stuff px (class 1); node 1: 4 px of id 1, 4 stuff px
    obs = graph.Observations(
        num_nodes=2, num_frames=2, mask_frame=a(0, 1), mask_local=a(1, 1),
        mask_class=a(3, 3), mask_score=np.ones(2), hit_mask=a(0, 1, 0),
        hit_node=a(0, 0, 1), hit_count=a(5, 3, 4), vis_frame=a(0, 1, 0),
        vis_node=a(0, 0, 1), vis_area=a(12, 6, 8), vis_labelled=a(12, 6, 8),
        node_semantic=a(0, 10, 0, 8, 0, 4, 0, 4).reshape(2, 4))
    stuff = np.array([False, True, False, False])  # void, stuff, stuff-free, thing
    mask_instance = a(1, 1)
    np.testing.assert_array_equal(matching.vote_nodes(obs, mask_instance, min_share=0.2), [1, 1])
    np.testing.assert_array_equal(  # a tie keeps the id
        matching.vote_nodes(obs, mask_instance, min_share=0.2, stuff=stuff), [0, 1])
    with pytest.raises(ValueError, match="stuff must be bool"):
        matching.vote_nodes(obs, mask_instance, min_share=0.2, stuff=stuff[:3])


def test_a_mask_that_bleeds_onto_the_floor_in_some_views_leaves_the_floor_floor(cfg):
    """In 4 of 12 views the box's mask spills over the floor within 15 cm of the box (the
    detector's bleed): the floor there is stuff in most views, so it stays floor."""
    parts = sc.box_parts(centers=[(0.0, 0.0, 0.2)], halves=[(0.25, 0.25, 0.2)],
                         classes=[sc.BOX])
    c2w = sc.orbit(12)
    mesh, K, depth, sem, inst = sc.render(parts, c2w)
    from panrecon_jax.data import camera

    def ring(p):  # floor points within 15 cm of the box's footprint
        out = np.maximum(np.abs(p[:, 0]), np.abs(p[:, 1]))
        return (p[:, 2] < 0.01) & (out > 0.25) & (out < 0.4)

    for f in range(0, len(c2w), 3):
        uv = camera.pixel_grid(sc.H, sc.W).reshape(-1, 2)
        d = depth[f].reshape(-1)
        p = camera.camera_dirs(K[f], uv) * d[:, None] @ c2w[f][:3, :3].T + c2w[f][:3, 3]
        bleed = (ring(p) & (d > 0)).reshape(sc.H, sc.W)
        sem[f] = np.where(bleed, sc.BOX, sem[f])
        inst[f] = np.where(bleed, 1, inst[f])
    labels = sc.gt_labels(sem, inst, np.random.default_rng(0))
    cfg = cfg.copy_and_resolve_references()
    cfg.split_min_share = 0.0  # the vote alone (the ring would split off the box as a part)
    off = cfg.copy_and_resolve_references()
    off.vote_stuff_competes = False
    res_off = associate(mesh, K, c2w, depth, labels, sc.CLASSES, off)
    res_on = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    v = np.asarray(mesh.vertices)
    seen = sc.seen_once(mesh, K, c2w, depth)
    near = seen & ring(v)
    top = seen & (mesh.vertex_attributes["instance"] == 1) & (v[:, 2] > 0.39)
    box = np.bincount(res_on.vertex_instance[top]).argmax()
    assert box > 0 and (res_on.vertex_instance[top] == box).mean() > 0.95
    assert (res_off.vertex_instance[near] == box).mean() > 0.9  # the vote took the bleed
    assert (res_on.vertex_instance[near] == 0).mean() > 0.95
    assert (res_on.vertex_class[near] == sc.FLOOR).mean() > 0.95


def _rugs_on_a_floor(c2w):
    """Two flat rugs side by side on the floor: one plane, so normals see one surface."""
    from panrecon_jax.data import camera

    parts = [sc.box_parts([], [], [])[0]]
    mesh, K, depth, sem, inst = sc.render(parts, c2w)

    def rug(p):
        on = (np.abs(p[:, 0]) < 0.6) & (np.abs(p[:, 1]) < 0.4)
        return np.where(on, np.where(p[:, 0] < 0, 1, 2), 0)

    v_inst = rug(np.asarray(mesh.vertices))
    mesh.vertex_attributes["instance"] = v_inst
    mesh.vertex_attributes["semantic"] = np.where(v_inst > 0, sc.BOX, sc.FLOOR)
    for f in range(len(c2w)):
        uv = camera.pixel_grid(sc.H, sc.W).reshape(-1, 2)
        d = depth[f].reshape(-1)
        p = camera.camera_dirs(K[f], uv) * d[:, None] @ c2w[f][:3, :3].T + c2w[f][:3, 3]
        r = np.where(d > 0, rug(p), 0).reshape(sc.H, sc.W)
        inst[f] = r
        sem[f] = np.where(r > 0, sc.BOX, sem[f])
    return mesh, K, depth, sem, inst


@pytest.mark.parametrize("merged", [(), (4,)])
def test_rugs_on_one_plane_are_split_by_the_masks_not_the_normals(cfg, merged):
    """Coplanar neighbours (touching cabinet fronts, rugs) are one superface by normals; the
    mask cuts split them, so each rug is its own instance even with a mask over both."""
    c2w = sc.orbit(12, height=1.8)
    mesh, K, depth, sem, inst = _rugs_on_a_floor(c2w)
    labels = sc.gt_labels(sem, inst, np.random.default_rng(2), merge={f: (1, 2) for f in merged})
    seen = sc.seen_once(mesh, K, c2w, depth)
    gt = np.where(seen, mesh.vertex_attributes["instance"], -1)
    normals_only = cfg.copy_and_resolve_references()
    normals_only.mask_cut_weight = 0.0
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, normals_only)
    assert res.num_instances < 2  # the plane is one superface: no rug can be told apart
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    (a, pa), (b, pb) = _dominant(res.vertex_instance, gt, 1), _dominant(res.vertex_instance, gt, 2)
    assert a > 0 and b > 0 and a != b and pa > 0.85 and pb > 0.85
    assert (res.vertex_instance[gt == 0] == 0).mean() > 0.97
    assert res.num_instances == 2


def test_mask_cut_fraction_counts_frames_that_see_an_edge_cut():
    from panrecon_jax.association.superfaces import mask_cut_fraction

    # vertices 0-3 in a row along x, seen by one camera 2 m above looking down
    v = np.array([[-0.3, 0, 0], [-0.1, 0, 0], [0.1, 0, 0], [0.3, 0, 0]], np.float64)
    edges = np.array([[0, 1], [1, 2], [2, 3]])
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z down, y flipped (a right-handed turn)
    c2w[2, 3] = 2.0
    depth = np.full((100, 100), 2.0, np.float32)
    half = np.zeros((100, 100), np.int64)
    half[:, 50:] = 2
    half[:, :50] = 1  # x < 0 -> mask 1, x > 0 -> mask 2
    whole = np.ones((100, 100), np.int64)
    left_only = np.where(half == 1, 1, 0)  # the right half in no mask
    none = np.zeros((100, 100), np.int64)
    frac = mask_cut_fraction(v, edges, np.repeat(K[None], 4, 0), np.repeat(c2w[None], 4, 0),
                             np.repeat(depth[None], 4, 0), [half, whole, left_only, none],
                             tol=0.05)
    # edge 1-2 is cut by `half` and `left_only`, whole in `whole`; `none` gives no evidence
    np.testing.assert_allclose(frac, [0.0, 2 / 3, 0.0])


def _votes_from_masks(frames, n_nodes):
    """graph.Votes of hand-made frames: each a list of masks (sets of member nodes); every
    node is seen and labelled in every frame, members touch their mask, nothing else does.
    Node edges: the given kept edges with 3 positive votes each."""
    import scipy.sparse as sp

    rows, cols, mask_frame = [], [], []
    for f, masks in enumerate(frames):
        for m in masks:
            q = len(mask_frame)
            mask_frame.append(f)
            rows += list(m)
            cols += [q] * len(m)
    q = len(mask_frame)
    member = sp.csr_matrix((np.ones(len(rows), np.int64), (rows, cols)), shape=(n_nodes, q))
    labelled = sp.csr_matrix(np.ones((n_nodes, len(frames)), np.int64))
    return member, labelled, np.asarray(mask_frame)


def test_agglomeration_does_not_chain_through_a_straddling_node():
    """Nodes 0-1 are object A, 3-4 object B, node 2 straddles them: in A's mask in half the
    frames and in B's in the other half, with kept edges 0-1, 0-2, 2-3, 3-4. Connected
    components fuse A and B through node 2; the mask-level votes keep them apart."""
    a_half = [[{0, 1, 2}, {3, 4}]] * 3
    b_half = [[{0, 1}, {2, 3, 4}]] * 3
    ea, eb = np.array([0, 0, 2, 3]), np.array([1, 2, 3, 4])

    def votes(frames):
        member, labelled, mask_frame = _votes_from_masks(frames, 5)
        return graph.Votes(edge_a=ea, edge_b=eb, positive=np.full(4, 3), negative=np.zeros(4, int),
                           member_count=np.asarray(member.sum(axis=1)).reshape(-1),
                           labelled_count=np.full(5, len(frames)), member=member,
                           labelled=labelled, touch=member, mask_frame=mask_frame)

    kw = dict(min_member_ratio=0.2, min_instance_nodes=1, min_edge_votes=2)
    v = votes(a_half + b_half)
    assert len(set(graph.cluster(v, 5, **kw))) == 1  # single linkage: one instance
    got = graph.agglomerate(v, 5, **kw)
    assert got[0] == got[1] and got[3] == got[4] and got[0] != got[3]
    assert got[2] not in (got[0], got[3])  # evidence for both sides cancels: on its own
    # mostly in A's masks (5 of 6 frames): it joins A, and B stays apart
    got = graph.agglomerate(votes(a_half + a_half[:2] + b_half[:1]), 5, **kw)
    assert got[0] == got[1] == got[2] and got[3] == got[4] and got[0] != got[3]


def test_grow_masks_reaches_a_world_radius_at_each_pixels_depth():
    ids = np.zeros((5, 12), np.int64)
    ids[:, 2] = 1  # a one-pixel line at 10 m
    ids[:, 9] = 2  # and one at 5 m
    depth = np.full((5, 12), 10.0)
    depth[:, 6:] = 5.0
    depth[0] = 0.0  # no depth: never grown
    out = visibility.grow_masks(ids, depth, radius_m=0.2, focal=10.0)  # 0.2 px at 10 m, 0.4 at 5
    np.testing.assert_array_equal(out, ids)  # under a pixel: nothing grows
    out = visibility.grow_masks(ids, depth, radius_m=2.0, focal=10.0)  # 2 px at 10 m, 4 at 5 m
    np.testing.assert_array_equal(out[1], [1, 1, 1, 1, 1, 0, 2, 2, 2, 2, 2, 2])
    np.testing.assert_array_equal(out[0], ids[0])
    assert (out[ids > 0] == ids[ids > 0]).all()  # a mask's own pixels keep their id


def test_grow_masks_thin_only_leaves_wide_masks_as_they_are():
    ids = np.zeros((20, 30), np.int64)
    ids[:, 3] = 1  # a line one pixel wide (inscribed half-width 1)
    ids[4:16, 12:26] = 2  # a block 12 x 14 pixels (half-width 6)
    depth = np.full(ids.shape, 10.0)
    out = visibility.grow_masks(ids, depth, radius_m=2.0, focal=10.0, thin_ratio=1.0)  # 2 px
    assert (out[:, 1:6] == 1).all() and (out[:, 0] == 0).all()
    np.testing.assert_array_equal(out[:, 8:], ids[:, 8:])  # the block did not grow
    grown = visibility.grow_masks(ids, depth, radius_m=2.0, focal=10.0)
    assert (grown == 2).sum() > (ids == 2).sum()  # without the rule it does


@pytest.mark.parametrize("seed", range(8))
def test_grow_masks_thin_rule_follows_its_definition_on_random_layouts(seed):
    """The per-box widths equal the definition: a mask grows iff the largest distance of its
    pixels to a pixel outside it (other masks included, the image's edge not) is under
    thin_ratio times its reach at its median depth."""
    rng = np.random.default_rng(seed)
    ids = np.zeros((40, 50), np.int64)
    for k in range(1, 6):
        y, x = rng.integers(0, 36), rng.integers(0, 46)
        ids[y:y + rng.integers(1, 15), x:x + rng.integers(1, 10)] = k
    depth = rng.uniform(2.0, 10.0, ids.shape)
    out = visibility.grow_masks(ids, depth, 0.2, 50.0, thin_ratio=1.0)
    grows = ids.copy()
    for k in np.unique(ids[ids > 0]):
        inside = ids == k
        if ndimage.distance_transform_edt(inside).max() >= 10.0 / np.median(depth[inside]):
            grows[inside] = -1
    dist, (iy, ix) = ndimage.distance_transform_edt(ids == 0, return_indices=True)
    reach = (ids == 0) & (dist <= 10.0 / depth) & (grows[iy, ix] > 0)
    want = ids.copy()
    want[reach] = ids[iy[reach], ix[reach]]
    np.testing.assert_array_equal(out, want)


def test_a_post_whose_masks_are_narrower_than_its_mesh_is_one_instance_with_the_band(cfg):
    """Masks eroded across a 10 cm post (half its pixels): its side faces overlap them too
    little to vote, so it splits and loses vertices; one mesh cell of band makes it whole."""
    parts = sc.box_parts([(0.0, 0.0, 0.4)], [(0.05, 0.05, 0.4)], [sc.BOX])
    c2w = sc.orbit(12)
    mesh, K, depth, sem, inst = sc.render(parts, c2w)
    thin = []
    for lab in sc.gt_labels(sem, inst, np.random.default_rng(0)):
        inside = ndimage.binary_erosion(lab.instance > 0, np.ones((1, 3), bool))
        thin.append(FrameLabels(np.where((lab.instance > 0) & ~inside, 0, lab.semantic),
                                np.where(inside, lab.instance, 0), lab.instance_class,
                                lab.instance_score))
    seen = sc.seen_once(mesh, K, c2w, depth)
    post = seen & (mesh.vertex_attributes["instance"] == 1)
    floor = seen & (mesh.vertex_attributes["instance"] == 0)

    def best_share(band):
        c = cfg.copy_and_resolve_references()
        c.mask_band_cells = band
        res = associate(mesh, K, c2w, depth, thin, sc.CLASSES, c)
        ids, count = np.unique(res.vertex_instance[post], return_counts=True)
        count = np.where(ids > 0, count, 0)
        assert (res.vertex_instance[floor] == 0).mean() > 0.99  # the band takes no floor
        return count.max() / post.sum(), res.num_instances

    share0, n0 = best_share(0.0)
    share1, n1 = best_share(1.0)
    assert n0 >= 2 and share0 < 0.5  # split, without the band
    assert n1 == 1 and share1 > 0.85
