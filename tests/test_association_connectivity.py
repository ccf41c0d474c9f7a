"""An instance's large parts that its own surface does not connect take ids of their own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from panrecon_jax.association.connectivity import split_disconnected
from panrecon_jax.config import load_config
from panrecon_jax.validate import config_problems

REPO = Path(__file__).resolve().parents[1]


def _row(sizes):
    """Nodes on a row, node k = sizes[k] vertices on a path, consecutive nodes joined by an edge;
    vertex positions 1 m apart along x (no two coincide)."""
    segment = np.repeat(np.arange(len(sizes)), sizes)
    v = segment.size
    edges = np.stack([np.arange(v - 1), np.arange(1, v)], 1)
    vertices = np.stack([np.arange(v, dtype=np.float64), np.zeros(v), np.zeros(v)], 1)
    return segment, edges, vertices


def test_a_part_cut_off_by_stuff_takes_a_new_id_with_the_class():
    segment, edges, vertices = _row([4, 4, 2, 3])  # node 2 is stuff between the parts
    inst, cls, parent, n = split_disconnected(np.array([1, 1, 0, 1]), np.array([0, 7]), segment,
                                      edges, vertices, min_share=0.1)
    np.testing.assert_array_equal(inst, [1, 1, 0, 2])  # the largest part (8 vertices) keeps 1
    np.testing.assert_array_equal(cls, [0, 7, 7])
    np.testing.assert_array_equal(parent, [0, 1, 1])
    assert n == 1


def test_small_parts_keep_the_id_and_zero_turns_the_step_off():
    segment, edges, vertices = _row([10, 2, 1])  # the last part: 1 of 11 vertices
    args = (np.array([1, 0, 1]), np.array([0, 3]), segment, edges, vertices)
    inst, cls, parent, n = split_disconnected(*args, min_share=0.1)
    np.testing.assert_array_equal(inst, [1, 0, 1])
    assert n == 0 and cls.tolist() == [0, 3]
    inst, cls, parent, n = split_disconnected(*args, min_share=0.05)
    np.testing.assert_array_equal(inst, [1, 0, 2])
    inst, cls, parent, n = split_disconnected(*args, min_share=0.0)
    np.testing.assert_array_equal(inst, [1, 0, 1])


def test_parts_of_two_instances_are_numbered_after_the_last_id_in_part_order():
    segment, edges, vertices = _row([3, 1, 3, 1, 2, 1, 2])
    node_inst = np.array([1, 0, 2, 0, 1, 0, 2])  # each instance in two parts
    inst, cls, parent, n = split_disconnected(node_inst, np.array([0, 4, 5]), segment, edges, vertices,
                                      min_share=0.1)
    np.testing.assert_array_equal(inst, [1, 0, 2, 0, 3, 0, 4])
    np.testing.assert_array_equal(cls, [0, 4, 5, 4, 5])
    np.testing.assert_array_equal(parent, [0, 1, 2, 1, 2])
    assert n == 2


def test_a_tie_keeps_the_id_on_the_first_part_and_empty_superfaces_split_nothing():
    segment, edges, vertices = _row([3, 1, 3])
    inst, _, _, n = split_disconnected(np.array([1, 0, 1]), np.array([0, 2]), segment, edges,
                                       vertices, min_share=0.1)
    assert n == 1 and inst.tolist() == [1, 0, 2]
    # node 3 has no vertex: a part of size 0 never takes a new id
    inst, cls, _, n = split_disconnected(np.array([1, 0, 1, 1]), np.array([0, 2]), segment,
                                         edges, vertices, min_share=0.1)
    assert n == 1 and inst.tolist() == [1, 0, 2, 1] and cls.tolist() == [0, 2, 2]


def test_unwelded_faces_that_share_positions_are_one_part():
    segment, edges, vertices = _row([3, 2, 3])
    edges = edges[~np.isin(edges, [2, 3, 4, 5]).any(1)]  # no edge through node 1 at all
    inst, _, _, n = split_disconnected(np.array([1, 0, 1]), np.array([0, 2]), segment, edges,
                                    vertices, min_share=0.1)
    assert n == 1 and inst.tolist() == [1, 0, 2]
    vertices[5] = vertices[2]  # node 2's first vertex sits on node 0's last (a box's edge)
    inst, _, _, n = split_disconnected(np.array([1, 0, 1]), np.array([0, 2]), segment, edges,
                                    vertices, min_share=0.1)
    assert n == 0 and inst.tolist() == [1, 0, 1]


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_the_share_is_validated(value):
    config = load_config(str(REPO / "configs" / "smoke.py"))
    assert not any("split_min_share" in p for p in config_problems(config))
    config.association.split_min_share = value
    assert any("association.split_min_share" in p for p in config_problems(config))
