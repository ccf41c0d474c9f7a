"""The class vote rewrites an instance's masks only where its vote is decisive."""

import numpy as np
import pytest

from panrecon_jax.association import matching
from panrecon_jax.perception.labels import FrameLabels

# 4 frames of 1x4 pixels, each with two masks: local 1 (left half) is global instance 1,
# local 2 (right half) global instance 2. Classes: 1 wall (stuff), 2 chair, 3 table.
SPLIT = [2, 3, 2, 3]  # instance 1: chair, table, chair, table (share 0.5)
DECISIVE = [3, 3, 3, 2]  # instance 2: table in 3 of 4 frames (share 0.75)


def _frames():
    labels, frame, local, inst, cls = [], [], [], [], []
    for f, (a, b) in enumerate(zip(SPLIT, DECISIVE)):
        classes = np.array([0, a, b], np.int32)
        ids = np.array([[1, 1, 2, 2]], np.uint16)
        labels.append(FrameLabels(semantic=classes[ids], instance=ids, instance_class=classes,
                                  instance_score=np.array([0.0, 0.8, 0.8], np.float32)))
        frame += [f, f]
        local += [1, 2]
        inst += [1, 2]
        cls += [a, b]
    return (labels, np.array(frame), np.array(local), np.array(inst), np.array(cls),
            np.full(len(cls), 0.8))


def _relabel(min_share):
    labels, frame, local, inst, cls, score = _frames()
    votes = matching.class_votes(inst, cls, score, num_instances=2, num_classes=4)
    icls = matching.instance_classes(votes)
    decisive = matching.decisive_votes(votes, min_share=min_share)
    out, _ = matching.relabel_frames(labels, frame, local, inst, score, icls, decisive=decisive)
    return icls, decisive, [lab.semantic[0].tolist() for lab in out]


def test_split_vote_keeps_each_mask_class_decisive_vote_rewrites():
    icls, decisive, sem = _relabel(0.7)
    assert decisive.tolist() == [False, False, True]
    assert icls.tolist() == [0, 2, 3]  # the instance's own class is still the winner
    for f, row in enumerate(sem):
        assert row[:2] == [SPLIT[f]] * 2  # split: perception's class kept
        assert row[2:] == [3, 3]  # decisive: the vote's class, frame 3's chair corrected


def test_share_zero_is_the_papers_vote_everywhere():
    icls, decisive, sem = _relabel(0.0)
    assert decisive.tolist() == [False, True, True]
    assert sem == [[2, 2, 3, 3]] * 4


def test_share_above_every_vote_keeps_perception_classes():
    _, decisive, sem = _relabel(0.8)
    assert not decisive.any()
    assert sem == [[a, a, b, b] for a, b in zip(SPLIT, DECISIVE)]


def test_votes_weighted_by_score_decide_the_share():
    labels, frame, local, inst, cls, score = _frames()
    score = np.where((inst == 1) & (cls == 2), 0.9, 0.1)  # confident chairs, weak tables
    votes = matching.class_votes(inst, cls, score, num_instances=2, num_classes=4)
    assert votes[1, 2] / votes[1].sum() == pytest.approx(0.9)
    assert matching.decisive_votes(votes, min_share=0.7).tolist() == [False, True, True]
    assert not matching.decisive_votes(votes, min_share=0.95)[1]


def test_bad_share_names_the_config_key():
    votes = np.zeros((2, 4))
    with pytest.raises(ValueError, match="class_vote_min_share"):
        matching.decisive_votes(votes, min_share=1.5)


def test_bad_share_is_reported_before_any_stage():
    from panrecon_jax.config import load_config
    from panrecon_jax.validate import config_problems

    config = load_config("configs/smoke.py")
    assert not [p for p in config_problems(config) if "class_vote_min_share" in p]
    config.association.class_vote_min_share = 1.5
    problems = [p for p in config_problems(config) if "class_vote_min_share" in p]
    assert problems and "[0, 1]" in problems[0]
