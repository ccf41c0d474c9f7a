"""export.vertex_labels (stages._mesh_labels), export.render_labels (stages._association_point_labels)
and the measurements of experiments/mesh_label_gap.py."""

import types

import numpy as np
import pytest

from panrecon_jax import stages
from panrecon_jax.config import base_defaults
from panrecon_jax.workdir import save_npz
from tests.conftest import load_experiment

THING = np.array([False, False, True])  # 1 wall (stuff), 2 chair (thing)


def _run(tmp_path, how, method="graph"):
    config = base_defaults()
    config.export.vertex_labels = how
    config.association.method = method
    logs = []
    return types.SimpleNamespace(config=config, path=lambda *p: tmp_path.joinpath(*p),
                                 log=logs.append, logs=logs)


def _field():
    # four export vertices the field labels: wall, chair #3, wall, chair #3
    return {"semantic": np.array([1, 2, 1, 2], np.int32), "instance": np.array([0, 3, 0, 3], np.int32),
            "rgb": np.zeros((4, 3), np.uint8)}


VERTS = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])


def _association(tmp_path):
    # stage-1 vertices 1 cm off the export ones: chair #5, wall, unknown (0), chair #5
    (tmp_path / "association").mkdir()
    save_npz(tmp_path / "association" / "vertices.npz", vertices=VERTS + [0, 0.01, 0],
             vertex_class=np.array([2, 1, 0, 2], np.int32),
             vertex_instance=np.array([5, 0, 0, 5], np.int32))


def test_association_labels_the_mesh_and_the_field_fills_its_unknown_vertices(tmp_path):
    _association(tmp_path)
    out = stages._mesh_labels(_run(tmp_path, "association"), VERTS, _field(), THING)
    assert out["semantic"].tolist() == [2, 1, 1, 2]  # vertex 2: the association has no class
    assert out["instance"].tolist() == [5, 0, 0, 5]  # stuff has instance 0
    assert out["rgb"].shape == (4, 3)
    same = stages._mesh_labels(_run(tmp_path, "field"), VERTS, _field(), THING)
    assert same["semantic"].tolist() == [1, 2, 1, 2] and same["instance"].tolist() == [0, 3, 0, 3]


def test_per_frame_baselines_keep_the_field_labels_and_bad_values_name_the_key(tmp_path):
    _association(tmp_path)
    r = _run(tmp_path, "association", method="linear_assignment")
    out = stages._mesh_labels(r, VERTS, _field(), THING)
    assert out["semantic"].tolist() == [1, 2, 1, 2] and any("field" in m for m in r.logs)
    with pytest.raises(ValueError, match="config.export.vertex_labels"):
        stages._mesh_labels(_run(tmp_path, "vertex"), VERTS, _field(), THING)


def test_render_labels_association_labels_points_by_their_nearest_stage1_vertex(tmp_path):
    _association(tmp_path)
    r = _run(tmp_path, "field")
    r.config.export.render_labels = "association"
    point_labels = stages._association_point_labels(r)
    cls, inst = point_labels(VERTS + [0, -0.02, 0.01])  # points near the stage-1 vertices
    assert cls.tolist() == [2, 1, 0, 2] and inst.tolist() == [5, 0, 0, 5]
    cls, inst = point_labels(np.zeros((0, 3)))
    assert cls.shape == inst.shape == (0,)
    r.config.export.render_labels = "field"
    assert stages._association_point_labels(r) is None
    per_frame = _run(tmp_path, "field", method="linear_assignment")
    per_frame.config.export.render_labels = "association"
    assert stages._association_point_labels(per_frame) is None  # no 3D labels: the heads'
    r.config.export.render_labels = "mesh"
    with pytest.raises(ValueError, match="config.export.render_labels"):
        stages._association_point_labels(r)


def test_override_labels_keeps_instances_on_thing_classes_only():
    from panrecon_jax.geometry.views import override_labels

    sem, ins = override_labels(np.array([1, 2, 2, 1]), np.array([0, 3, 3, 0]),
                               np.array([0, 1, 2, 2]), np.array([9, 9, 5, 5]), THING)
    assert sem.tolist() == [1, 1, 2, 2] and ins.tolist() == [0, 0, 5, 5]
    assert sem.dtype == ins.dtype == np.int32


def test_vertex_labels_is_validated_before_any_stage():
    from panrecon_jax.config import load_config
    from panrecon_jax.validate import config_problems

    config = load_config("configs/smoke.py")
    assert not [p for p in config_problems(config) if "vertex_labels" in p]
    config.export.vertex_labels = "vertex"
    problems = [p for p in config_problems(config) if "vertex_labels" in p]
    assert problems and "association" in problems[0]
    config.export.render_labels = "mesh"
    problems = [p for p in config_problems(config) if "render_labels" in p]
    assert problems and "association" in problems[0]


def test_gap_scores_weights_and_instance_oracle():
    gap = load_experiment("mesh_label_gap")
    gt = np.array([1, 1, 1, 2, 2, 2])
    pred = np.array([1, 1, 2, 2, 2, 1])
    plain = gap._scores(pred, np.zeros(6, np.int64), gt, np.zeros(6, np.int64), 2)
    ones = gap._scores(pred, None, gt, None, 2, weight=np.ones(6))
    assert plain["miou"] == pytest.approx(ones["miou"]) == pytest.approx(100 * 0.5)
    # the wrong vertices carry almost no area: the area-weighted score is nearly perfect
    w = np.array([1, 1, 1e-6, 1, 1, 1e-6])
    assert gap._scores(pred, None, gt, None, 2, weight=w)["miou"] > 99.9
    # GT instance 7 is mostly predicted as 4; GT instance 8 is predicted nowhere: a fresh id
    best = gap._best_pred_instance(np.array([4, 4, 9, 0, 0]), np.array([7, 7, 7, 8, 0]))
    assert best[7] == 4 and best[8] not in (0, 4, 9) and best[0] == 0
    top = gap._top_confusions(pred, gt, ["wall", "chair"])
    assert top == {"wall->chair": pytest.approx(100 / 6, abs=0.01),
                   "chair->wall": pytest.approx(100 / 6, abs=0.01)}
