"""Label preparation (overlaps by score, stuff without instance) and overlays."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.perception.label_prep import Detection, prepare_labels
from panrecon_jax.perception.overlay import instance_edges, overlay

REG = ClassRegistry.from_specs(["wall|wall|stuff", "chair|chair|thing", "sofa|sofa. couch|thing"])
WALL, CHAIR, SOFA = 1, 2, 3


def rect(y0, y1, x0, x1, hw=(10, 12)):
    m = np.zeros(hw, bool)
    m[y0:y1, x0:x1] = True
    return m


def test_overlap_goes_to_the_higher_score():
    a = Detection(rect(0, 6, 0, 6), CHAIR, 0.4)
    b = Detection(rect(3, 9, 3, 9), SOFA, 0.9)
    lab = prepare_labels([a, b], REG, (10, 12))
    assert lab.semantic[4, 4] == SOFA and lab.semantic[1, 1] == CHAIR
    assert lab.instance[4, 4] == 2 and lab.instance[1, 1] == 1  # ids in detection order
    np.testing.assert_array_equal(lab.instance_class, [0, CHAIR, SOFA])
    np.testing.assert_allclose(lab.instance_score, [0, 0.4, 0.9])
    lab2 = prepare_labels([b, a], REG, (10, 12))  # order changes ids, not the winner
    assert lab2.semantic[4, 4] == SOFA and lab2.instance[4, 4] == 1


def test_stuff_gives_semantics_but_no_instance():
    wall = Detection(rect(0, 10, 0, 12), WALL, 0.95)
    chair = Detection(rect(2, 5, 2, 5), CHAIR, 0.5)
    lab = prepare_labels([wall, chair], REG, (10, 12))
    assert (lab.semantic == WALL).all()  # the wall outscores the chair everywhere
    assert (lab.instance == 0).all() and lab.num_instances == 0
    lab = prepare_labels([Detection(rect(0, 10, 0, 12), WALL, 0.3), chair], REG, (10, 12))
    assert lab.num_instances == 1 and lab.instance[3, 3] == 1 and lab.instance[8, 8] == 0
    assert lab.semantic[8, 8] == WALL


def test_fully_covered_detection_gets_no_id_and_unclaimed_is_unknown():
    big = Detection(rect(0, 8, 0, 8), SOFA, 0.9)
    hidden = Detection(rect(1, 3, 1, 3), CHAIR, 0.2)
    lab = prepare_labels([hidden, big], REG, (10, 12))
    assert lab.num_instances == 1 and lab.instance_class[1] == SOFA
    assert lab.semantic[9, 11] == 0 and lab.instance[9, 11] == 0
    empty = prepare_labels([], REG, (4, 5))
    assert empty.semantic.shape == (4, 5) and empty.num_instances == 0


@given(st.lists(st.tuples(st.integers(0, 9), st.integers(0, 11), st.integers(1, 3),
                          st.floats(0.0, 1.0)), min_size=1, max_size=6))
def test_every_claimed_pixel_takes_the_best_covering_mask(specs):
    dets = [Detection(rect(y, min(y + 5, 10), x, min(x + 6, 12)), c, s) for y, x, c, s in specs]
    lab = prepare_labels(dets, REG, (10, 12))
    masks = np.stack([d.mask for d in dets])
    scores = np.array([d.score for d in dets])
    best = np.where(masks, scores[:, None, None], -1.0).max(0)
    covered = masks.any(0)
    assert ((lab.semantic > 0) == covered).all()
    # the pixel's class is that of a covering mask with the best score there
    classes = np.array([d.class_id for d in dets])[:, None, None]
    top = masks & (scores[:, None, None] == best)
    assert ((top & (classes == lab.semantic)).any(0) == covered).all()
    ids = lab.instance[covered & REG.thing_mask()[lab.semantic]]
    assert (ids > 0).all()
    assert (lab.instance[~covered] == 0).all()


def test_bad_detections_are_rejected():
    with pytest.raises(ValueError, match="mask shape"):
        prepare_labels([Detection(np.zeros((3, 3), bool), CHAIR, 0.5)], REG, (4, 4))
    with pytest.raises(ValueError, match="class id 7"):
        prepare_labels([Detection(np.zeros((4, 4), bool), 7, 0.5)], REG, (4, 4))


def test_overlay_blends_known_pixels_and_outlines_instances():
    rgb = np.full((10, 12, 3), 100, np.uint8)
    lab = prepare_labels([Detection(rect(2, 6, 2, 6), CHAIR, 0.5)], REG, (10, 12))
    out = overlay(rgb, lab, REG, alpha=0.5)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[9, 11], rgb[9, 11])  # unknown left as is
    edges = instance_edges(lab.instance)
    assert edges[2, 3] and not edges[4, 4] and edges.sum() == 12  # the 4 x 4 square's rim
    want = np.round(0.5 * 100 + 0.5 * REG.colors()[CHAIR].astype(float))
    np.testing.assert_array_equal(out[4, 4], want)
