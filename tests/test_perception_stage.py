"""The perception stage: storage, resume, PCA basis, the precomputed format and its checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from panrecon_jax.perception import stage
from panrecon_jax.perception.features import PCA
from panrecon_jax.perception.precomputed import (read_frame_labels, write_frame_labels)
from panrecon_jax.perception.pixel_features import PixelFeatures
from panrecon_jax.perception.stage import load_pca, load_perception, run_perception
from panrecon_jax.workdir import read_image, write_png
from perception_toy import count_mask_calls, toy_config, toy_scene


@pytest.fixture(scope="module")
def done_run(tmp_path_factory):
    config = toy_config({"perception.features.keep_raw": True})
    scene = toy_scene(config)
    work = tmp_path_factory.mktemp("run")
    run_perception(scene, config, work)
    return config, scene, work


def test_stage_writes_labels_overlays_features_and_marker(done_run):
    config, scene, work = done_run
    out = work / "perception"
    done = json.loads((out / "done.json").read_text())
    assert done["frames"] == scene.names and done["feature_shape"] == [6, 9, 12, 8]
    for name in scene.names:
        assert read_image(out / f"{name}.instance.png", unchanged=True).dtype == np.uint16
        assert read_image(out / "overlays" / f"{name}.png").shape == (120, 160, 3)
    labels, feats = load_perception(work)
    assert len(labels) == 6 and feats.dtype == np.float16 and feats.shape == (6, 9, 12, 8)
    sub, sub_feats = load_perception(work, ["frame004", "frame001"])
    np.testing.assert_array_equal(sub[0].semantic, labels[4].semantic)
    np.testing.assert_array_equal(sub_feats[1], feats[1])
    with pytest.raises(KeyError, match="frame999"):
        load_perception(work, ["frame999"])


def test_stored_pca_basis_reproduces_the_features(done_run):
    config, scene, work = done_run
    pca = load_pca(work)
    assert isinstance(pca, PCA) and pca.dim == 8 and 0.5 < pca.explained_ratio.sum() <= 1.0
    raw = np.load(work / "perception" / "raw_features" / "frame002.npy")
    _, feats = load_perception(work)
    np.testing.assert_allclose(pca.transform(raw), feats[2].astype(np.float32), atol=2e-2,
                               rtol=1e-2)
    # the raw features are those of the default (pixel-only simulated) backend, as float16
    fresh = PixelFeatures.from_config(config)(np.asarray(scene.rgb[2]), 2, "frame002")
    np.testing.assert_allclose(raw, fresh, atol=1e-2)


def test_rerun_resumes_after_a_kill(tmp_path, monkeypatch):
    config = toy_config()
    scene = toy_scene(config)
    calls = []
    count_mask_calls(monkeypatch, calls, fail_at=3)
    with pytest.raises(KeyboardInterrupt):
        run_perception(scene, config, tmp_path)
    assert calls == [0, 1, 2] and not (tmp_path / "perception" / "done.json").exists()
    with pytest.raises(FileNotFoundError, match="not complete"):
        load_perception(tmp_path)
    calls.clear()
    count_mask_calls(monkeypatch, calls)
    run_perception(scene, config, tmp_path)
    assert calls == [3, 4, 5]
    calls.clear()
    run_perception(scene, config, tmp_path)  # complete: nothing recomputed
    assert calls == []
    changed = toy_config({"perception.simulated.preset": "hard"})
    run_perception(scene, changed, tmp_path)  # another config: everything recomputed
    assert calls == list(range(6))


def test_bad_prompt_lists_are_reported_with_the_config_key(tmp_path):
    scene = toy_scene(toy_config())
    for classes, msg in (((), "empty"), (("chair|chair|thing", "chair|chair|thing"), "duplicate")):
        with pytest.raises(ValueError, match=rf"config.data.classes.*{msg}"):
            run_perception(scene, toy_config({"data.classes": classes}), tmp_path)


def test_precomputed_round_trip_gives_identical_labels(done_run, tmp_path):
    config, scene, work = done_run
    registry = stage.prompt_registry(config)
    ext = tmp_path / "external"
    labels, _ = load_perception(work)
    for name, lab in zip(scene.names, labels):
        write_frame_labels(ext, name, lab, registry)
        np.save(ext / f"{name}.npy", np.ones((3, 4, 16), np.float32) * len(name))
    cfg = toy_config({"perception.masks.backend": "precomputed",
                      "perception.features.backend": "precomputed",
                      "perception.precomputed.path": str(ext)})
    run_perception(scene, cfg, tmp_path / "run")
    again, feats = load_perception(tmp_path / "run")
    for a, b in zip(labels, again):
        for field in ("semantic", "instance", "instance_class", "instance_score"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert feats.shape == (6, 3, 4, 8)


def write_external(folder, name, inst, items, semantic=None):
    write_png(folder / f"{name}.instance.png", inst.astype(np.uint16))
    (folder / f"{name}.json").write_text(json.dumps({"instances": items}))
    if semantic is not None:
        write_png(folder / f"{name}.semantic.png", semantic.astype(np.uint16))


def test_precomputed_reader_renumbers_ids_and_maps_prompt_words(tmp_path):
    registry = stage.prompt_registry(toy_config())
    inst = np.zeros((6, 8), np.uint16)
    inst[0:3, 0:3], inst[3:6, 4:8], inst[0:2, 5:8] = 7, 3, 9
    items = [{"id": 7, "class": "couch", "score": 0.8}, {"id": 3, "class": "chair", "score": 0.6},
             {"id": 9, "class": "wall", "score": 0.5}]
    write_external(tmp_path, "f", inst, items)
    lab = read_frame_labels(tmp_path, "f", registry, (6, 8))
    assert lab.num_instances == 2  # the wall is stuff: semantics only
    assert lab.instance[4, 5] == 1 and lab.instance[1, 1] == 2  # ids 3, 7 -> 1, 2
    assert lab.semantic[1, 1] == registry.id_of("sofa") and lab.semantic[0, 6] == \
        registry.id_of("wall")
    assert lab.instance[0, 6] == 0 and lab.semantic[5, 0] == 0


@pytest.mark.parametrize("case, error, match", [
    ("missing", FileNotFoundError, r"f\.instance\.png: missing for frame 'f'"),
    ("unlisted", ValueError, r"ids \[5\] are in the PNG but not listed"),
    ("class", ValueError, r"class 'spaceship', which is neither"),
    ("size", ValueError, r"8x6 \(WxH\) but the frame is 10x6"),
    ("duplicate", ValueError, r"listed more than once: \[1\]"),
    ("semantic", ValueError, r"semantic id 40 outside"),
    ("json", ValueError, r"expected \{\"instances\""),
])
def test_precomputed_validation_errors_name_the_file(tmp_path, case, error, match):
    registry = stage.prompt_registry(toy_config())
    inst = np.zeros((6, 8), np.uint16)
    inst[1:3, 1:3] = 1
    items = [{"id": 1, "class": "chair", "score": 0.9}]
    hw = (6, 8)
    if case == "unlisted":
        inst[4, 4] = 5
    if case == "class":
        items[0]["class"] = "spaceship"
    if case == "size":
        hw = (6, 10)
    if case == "duplicate":
        items.append(dict(items[0]))
    sem = np.full((6, 8), 40) if case == "semantic" else None
    if case != "missing":
        write_external(tmp_path, "f", inst, items, sem)
    if case == "json":
        (tmp_path / "f.json").write_text(json.dumps([1, 2]))
    with pytest.raises(error, match=match):
        read_frame_labels(tmp_path, "f", registry, hw)


def test_precomputed_feature_and_folder_errors(tmp_path):
    from panrecon_jax.perception.precomputed import PrecomputedMasks, read_features
    np.save(tmp_path / "a.npy", np.zeros((4, 5), np.float32))
    with pytest.raises(ValueError, match=r"a\.npy: features must be float \[h, w, c\]"):
        read_features(tmp_path, "a")
    with pytest.raises(FileNotFoundError, match="feature file missing for frame 'b'"):
        read_features(tmp_path, "b")
    with pytest.raises(FileNotFoundError, match="perception.precomputed.path"):
        PrecomputedMasks(tmp_path / "nowhere", stage.prompt_registry(toy_config()))
