"""Up-facing stuff (a floor) that faces sideways or down joins its thing neighbour."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import assoc_scenes as sc
from panrecon_jax.association import associate, orientation
from panrecon_jax.config import load_config
from panrecon_jax.data import camera
from panrecon_jax.validate import config_problems

REPO = Path(__file__).resolve().parents[1]
FLOOR_ONLY = np.array([False, False, True, False, False, False])  # void, wall, floor, ...


def _chain():
    """Five nodes of two vertices each on a path 0-1-2-3-4 (node k = vertices 2k, 2k+1)."""
    segment = np.repeat(np.arange(5), 2)
    edges = np.array([[2 * k + 1, 2 * k + 2] for k in range(4)] + [[2 * k, 2 * k + 1]
                                                                   for k in range(5)])
    return segment, edges


def test_a_floor_node_facing_down_takes_its_neighbours_instance_and_class():
    segment, edges = _chain()
    inst = np.array([0, 0, 3, 0, 0])  # node 2 is thing instance 3 (class 4, a table)
    cls = np.array([sc.FLOOR, sc.FLOOR, 4, sc.FLOOR, sc.WALL])
    up_cos = np.array([0.99, -0.6, 0.2, 0.1, -1.0])
    instance_class = np.array([0, 3, 3, 4])
    new_inst, new_cls, joined = orientation.join_misoriented_stuff(
        inst, cls, instance_class, segment, edges, up_cos, FLOOR_ONLY, min_cosine=0.0, rounds=3)
    # node 1 faces down, node 3 faces sideways (0.1 < 0 is false: stays floor at cosine 0)
    np.testing.assert_array_equal(new_inst, [0, 3, 3, 0, 0])
    np.testing.assert_array_equal(new_cls, [sc.FLOOR, 4, 4, sc.FLOOR, sc.WALL])
    assert joined == 1
    # at a stricter cosine node 3 joins too; node 0 faces up, node 4 is wall: both stay
    new_inst, _, joined = orientation.join_misoriented_stuff(
        inst, cls, instance_class, segment, edges, up_cos, FLOOR_ONLY, min_cosine=0.5, rounds=3)
    np.testing.assert_array_equal(new_inst, [0, 3, 3, 3, 0])
    assert joined == 2


def test_a_chain_of_misoriented_nodes_joins_over_rounds_and_an_isolated_one_stays():
    segment, edges = _chain()
    inst = np.array([2, 0, 0, 0, 0])
    cls = np.full(5, sc.FLOOR)
    cls[0] = sc.CHAIR
    up_cos = np.array([0.0, -0.5, -0.5, -0.5, 0.9])
    instance_class = np.array([0, 0, sc.CHAIR])
    args = (inst, cls, instance_class, segment, edges, up_cos, FLOOR_ONLY)
    one, _, _ = orientation.join_misoriented_stuff(*args, min_cosine=0.0, rounds=1)
    np.testing.assert_array_equal(one, [2, 2, 0, 0, 0])
    three, cls3, joined = orientation.join_misoriented_stuff(*args, min_cosine=0.0, rounds=3)
    np.testing.assert_array_equal(three, [2, 2, 2, 2, 0])
    assert joined == 3 and (cls3[:4] == sc.CHAIR).all() and cls3[4] == sc.FLOOR
    # no thing anywhere: nothing moves
    none, _, joined = orientation.join_misoriented_stuff(
        np.zeros(5, np.int64), np.full(5, sc.FLOOR), np.array([0]), segment, edges, up_cos,
        FLOOR_ONLY, min_cosine=0.0, rounds=3)
    assert joined == 0 and (none == 0).all()


def test_most_shared_edges_win_and_ties_take_the_lower_id():
    # node 0 borders node 1 (instance 5) by two edges and node 2 (instance 4) by one
    segment = np.array([0, 0, 1, 1, 2])
    edges = np.array([[0, 2], [1, 3], [0, 4]])
    inst, cls = np.array([0, 5, 4]), np.array([sc.FLOOR, sc.CHAIR, sc.TABLE])
    ic = np.array([0, 0, 0, 0, sc.TABLE, sc.CHAIR])
    out, _, _ = orientation.join_misoriented_stuff(inst, cls, ic, segment, edges,
                                                   np.array([-1.0, 0, 0]), FLOOR_ONLY,
                                                   min_cosine=0.0, rounds=3)
    assert out[0] == 5
    tie = np.array([[0, 2], [0, 4]])
    out, _, _ = orientation.join_misoriented_stuff(inst, cls, ic, segment, tie,
                                                   np.array([-1.0, 0, 0]), FLOOR_ONLY,
                                                   min_cosine=0.0, rounds=3)
    assert out[0] == 4


def test_up_facing_classes_and_node_cosines():
    np.testing.assert_array_equal(orientation.up_facing_classes(sc.CLASSES, "floor, road"),
                                  FLOOR_ONLY)  # road is not one of the scene's classes
    assert not orientation.up_facing_classes(sc.CLASSES, "").any()
    normals = np.array([[0, 0, 1.0], [0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0]])
    cos = orientation.node_up_cosine(np.array([0, 0, 1, 1]), normals, np.array([0, 0, 1.0]), 3)
    np.testing.assert_allclose(cos, [1.0, -0.5, 0.0])


@pytest.mark.parametrize("key,value", [("up_facing_min_cosine", 1.5), ("up_facing_rounds", 0)])
def test_up_facing_settings_are_validated(key, value):
    config = load_config(str(REPO / "configs" / "smoke.py"))
    assert not any("up_facing" in p for p in config_problems(config))
    config.association[key] = value
    assert any(f"association.{key}" in p for p in config_problems(config))


def test_a_boxs_lower_sides_labelled_floor_join_the_box_and_the_frames_stay():
    """Every frame's masks call the lower 25 cm of one box floor (a chair's legs and the
    shade under its seat): those side superfaces face sideways, so they rejoin the box."""
    parts = sc.box_parts(centers=[(-0.3, 0.0, 0.2), (0.3, 0.0, 0.2)],
                         halves=[(0.25, 0.25, 0.2)] * 2, classes=[sc.CHAIR, sc.TABLE])
    c2w = sc.orbit(12)
    mesh, K, depth, sem, inst = sc.render(parts, c2w)
    for f in range(len(c2w)):
        uv = camera.pixel_grid(sc.H, sc.W).reshape(-1, 2)
        d = depth[f].reshape(-1)
        p = camera.camera_dirs(K[f], uv) * d[:, None] @ c2w[f][:3, :3].T + c2w[f][:3, 3]
        low = ((p[:, 2] < 0.25) & (d > 0)).reshape(sc.H, sc.W) & (inst[f] == 1)
        sem[f] = np.where(low, sc.FLOOR, sem[f])
        inst[f] = np.where(low, 0, inst[f])
    labels = sc.gt_labels(sem, inst, np.random.default_rng(0))
    cfg = load_config(str(REPO / "configs" / "smoke.py")).association
    # the plain node vote: with stuff competing, a whole side whose lower 25 cm (62 %) the
    # masks call floor turns floor, and this mesh's box sides share no mesh edge (unwelded
    # faces) through which it could rejoin the box; a reconstructed mesh is welded
    cfg.vote_stuff_competes = False
    off = cfg.copy_and_resolve_references()
    off.up_facing_stuff = ""
    res_off = associate(mesh, K, c2w, depth, labels, sc.CLASSES, off)
    res_on = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    v = np.asarray(mesh.vertices)
    seen = sc.seen_once(mesh, K, c2w, depth)
    gt = mesh.vertex_attributes["instance"]
    normals = np.asarray(mesh.vertex_normals)
    lower_side = (seen & (gt == 1) & (v[:, 2] > 0.02) & (v[:, 2] < 0.2)
                  & (np.abs(normals[:, 2]) < 0.5))
    upper = seen & (gt == 1) & (v[:, 2] > 0.3)
    box = np.bincount(res_on.vertex_instance[upper]).argmax()
    assert box > 0
    # without the step the superfaces under the floor band vote floor (about 60 % of them on
    # this coarse mesh, the rest share a superface with the box's upper part)
    assert (res_off.vertex_instance[lower_side] == box).mean() < 0.7
    assert (res_on.vertex_instance[lower_side] == box).mean() > 0.95
    assert (res_on.vertex_class[lower_side] == sc.CHAIR).mean() > 0.95
    floor = seen & (gt == 0) & (v[:, 2] < 0.01)
    assert (res_on.vertex_instance[floor] == 0).mean() > 0.97  # the floor itself stays
    assert res_on.stats["misoriented_stuff_joined"] > 0
    for a, b in zip(res_off.associated, res_on.associated):  # the frames' labels are untouched
        np.testing.assert_array_equal(a.instance, b.instance)
        np.testing.assert_array_equal(a.semantic, b.semantic)
