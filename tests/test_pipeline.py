"""The whole pipeline on the smoke config: every stage's outputs, resume, re-evaluation."""

import json

import numpy as np
import pytest

from panrecon_jax import pipeline
from panrecon_jax.config import load_config
from panrecon_jax.export.meshes import read_labelled_ply
from tests.conftest import load_experiment


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("smoke")
    config = load_config("configs/smoke.py", {"workdir": str(workdir),
                                              "pipeline.stop_after": "association"})
    logs = []
    pipeline.run(config, log=logs.append)  # a run stopped after association ("killed")
    config = load_config("configs/smoke.py", {"workdir": str(workdir)})
    logs2 = []
    metrics = pipeline.run(config, log=logs2.append)  # the same command continues it
    return workdir, config, metrics, logs, logs2


def test_stop_after_then_rerun_continues_without_redoing_stages(smoke_run):
    workdir, _, _, logs, logs2 = smoke_run
    assert any("association: done" in line for line in logs)
    assert not any("stage2" in line for line in logs)
    for stage in ("stage1", "perception", "association"):
        assert any(f"{stage}: complete, skipped" in line for line in logs2), stage
    for stage in ("stage2", "export", "eval"):
        assert any(f"{stage}: done" in line for line in logs2), stage


def test_workdir_holds_every_stage_output(smoke_run):
    workdir = smoke_run[0]
    for rel in ("config.json", "scene_norm.json", "stage1/mesh.ply", "stage1/mesh_metrics.json",
                "stage1/metrics.jsonl", "perception/done.json", "association/done.json",
                "stage2/metrics.jsonl", "export/panoptic_mesh.ply", "export/panoptic.glb",
                "export/pointcloud.ply", "export/classes.json", "eval/metrics.json",
                "eval/report.md", "eval/timings.json"):
        assert (workdir / rel).is_file(), rel
    assert list((workdir / "export" / "renders").glob("*_panoptic.png"))


def test_panoptic_mesh_labels_are_consistent(smoke_run):
    workdir, config = smoke_run[0], smoke_run[1]
    ply = read_labelled_ply(workdir / "export" / "panoptic_mesh.ply")
    sem, ins, pan = ply["semantic"], ply["instance"], ply["panoptic"]
    assert len(sem) == len(ply["vertices"]) > 100
    assert np.array_equal(pan, sem * 1000 + ins)
    classes = json.loads((workdir / "export" / "classes.json").read_text())
    assert sem.max() <= len(config.data.classes)
    assert classes  # names, thing/stuff and colours for every id


def test_metrics_json_has_the_documented_keys(smoke_run):
    workdir, metrics = smoke_run[0], smoke_run[2]
    saved = json.loads((workdir / "eval" / "metrics.json").read_text())
    assert saved == metrics
    for key in ("pq_s", "sq", "rq", "miou", "macc", "mcov", "mwcov", "acc_cm", "comp_cm",
                "chamfer_l1_cm", "fscore_5cm", "mesh_miou", "mesh_mcov"):
        assert isinstance(saved[key], (int, float)) and np.isfinite(saved[key]), key
    assert saved["protocol"] == "panoptic_lifting"
    assert saved["render_labels"] == "association"  # the views show the labelled mesh's labels
    for key in ("pq_s", "miou", "mcov", "offpath_pq_s", "offpath_miou", "offpath_mcov"):
        assert 0.0 <= saved[key] <= 100.0, key  # off-path views are scored separately
    timings = json.loads((workdir / "eval" / "timings.json").read_text())
    assert set(pipeline.STAGES) <= set(timings) and timings["total"] > 0


def test_the_report_gives_each_class_its_iou_and_they_average_to_the_miou(smoke_run):
    workdir, metrics = smoke_run[0], smoke_run[2]
    per_class = json.loads((workdir / "eval" / "report_data.json").read_text())[
        "metrics"]["per_class"]
    ious = [v["iou"] for v in per_class.values() if "iou" in v]
    assert ious and np.mean(ious) * 100 == pytest.approx(metrics["miou"], abs=1e-6)
    table = (workdir / "eval" / "report.md").read_text().split("## Per class")[1]
    header = next(line for line in table.splitlines() if line.startswith("| class"))
    assert "| iou (%) |" in header


def test_evaluate_reruns_eval_with_the_other_protocol(smoke_run):
    workdir = smoke_run[0]
    metrics = pipeline.evaluate(workdir, protocol="authors", log=lambda s: None)
    assert metrics["protocol"] == "authors"
    assert "authors" in (workdir / "eval" / "report.md").read_text()


def test_export_and_eval_reuse_stage_ones_mesh_while_stage_two_keeps_the_geometry(smoke_run):
    """train.stage2_frozen leaves the SDF as stage 1 made it: export takes stage 1's mesh
    file instead of extracting the same one again, and eval its mesh metrics."""
    workdir, _, metrics, _, logs2 = smoke_run
    assert any("kept stage 1's geometry" in line for line in logs2)
    assert (workdir / "stage2" / "mesh.ply").read_bytes() == \
        (workdir / "stage1" / "mesh.ply").read_bytes()
    stage1 = json.loads((workdir / "stage1" / "mesh_metrics.json").read_text())
    assert {k: metrics[k] for k in stage1} == stage1


def test_stored_mesh_metrics_count_only_under_the_same_settings_and_ground_truth(smoke_run):
    import dataclasses

    from panrecon_jax import stages

    workdir, config = smoke_run[0], smoke_run[1]
    record = json.loads((workdir / "stage1" / stages.MESH_GEOMETRY).read_text())
    r = pipeline.Run(config)
    stored = json.loads((workdir / "stage1" / "mesh_metrics.json").read_text())
    assert stages._stage1_mesh_metrics(r, record) == stored
    more = load_config("configs/smoke.py", {"workdir": str(workdir), "eval.mesh_samples":
                                            int(config.eval.mesh_samples) + 1})
    assert stages._stage1_mesh_metrics(pipeline.Run(more), record) is None
    moved = pipeline.Run(config)
    gt = moved.scene.gt_mesh.copy()
    gt.vertices = gt.vertices + 0.01
    moved.scene = dataclasses.replace(moved.scene, gt_mesh=gt, validate=False)
    assert stages._stage1_mesh_metrics(moved, record) is None
    path = workdir / "stage1" / "mesh_metrics.json"
    try:  # stage 1 without metrics (no GT mesh then): nothing to reuse
        path.rename(path.with_suffix(".bak"))
        assert stages._stage1_mesh_metrics(r, record) is None
    finally:
        path.with_suffix(".bak").rename(path)


def test_a_changed_geometry_is_meshed_anew(smoke_run, tmp_path):
    """The record's fingerprint follows the geometry's params only (a changed table entry
    changes it, a label head does not); a stage 2 that trains the geometry gets its own mesh."""
    import shutil

    import jax

    from panrecon_jax import stages
    from panrecon_jax.train import loop

    workdir = tmp_path / "run"
    shutil.copytree(smoke_run[0], workdir)
    config = load_config("configs/smoke.py", {"workdir": str(workdir)})
    r = pipeline.Run(config)
    params = loop.load_params(config, 2, workdir / "stage2")
    record = json.loads((workdir / "stage1" / stages.MESH_GEOMETRY).read_text())
    assert stages._geometry_fingerprint(r, params) == record["geometry_sha256"]
    heads = {**params, "instance": jax.tree.map(lambda v: np.asarray(v) + 1.0, params["instance"])}
    assert stages._geometry_fingerprint(r, heads) == record["geometry_sha256"]
    table = np.array(params["grid"]["geometry"])  # [rows, F]
    table.reshape(-1)[0] += 1e-3
    moved = {**params, "grid": {**params["grid"], "geometry": table}}
    assert stages._geometry_fingerprint(r, moved) != record["geometry_sha256"]
    logs = []
    trained = load_config("configs/smoke.py", {"workdir": str(workdir),
                                               "train.stage2_frozen": False,
                                               "pipeline.rerun": "stage2,export,eval"})
    metrics = pipeline.run(trained, log=logs.append)
    assert any("export: done" in line for line in logs)
    assert not any("kept stage 1's geometry" in line for line in logs)
    params = loop.load_params(trained, 2, workdir / "stage2")
    assert stages._geometry_fingerprint(r, params) != record["geometry_sha256"]
    import trimesh

    ply = read_labelled_ply(workdir / "export" / "panoptic_mesh.ply")
    fresh = stages._mesh_metrics(pipeline.Run(trained), trimesh.Trimesh(
        ply["vertices"], ply["faces"], process=False))
    assert {k: metrics[k] for k in fresh} == pytest.approx(fresh)  # measured, not stage 1's
    assert fresh != json.loads((workdir / "stage1" / "mesh_metrics.json").read_text())


def test_bad_stage_names_are_errors():
    with pytest.raises(ValueError, match="stop_after"):
        pipeline.run(load_config("configs/smoke.py", {"pipeline.stop_after": "stage3"}))
    with pytest.raises(ValueError, match="rerun"):
        pipeline.run(load_config("configs/smoke.py", {"pipeline.rerun": "stage1,bogus"}))


def test_rerun_starts_a_stage_over_but_a_killed_stage_resumes(tmp_path, monkeypatch):
    """A recomputed stage loses its checkpoint; an incomplete one (killed run) keeps it."""
    seen = {}

    def fake(stage):
        def fn(r):
            ckpt = r.path(stage, "ckpt", "state.msgpack")
            seen[stage] = ckpt.exists()
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            ckpt.write_bytes(b"x")
        return fn

    monkeypatch.setattr(pipeline, "_stage_fns", lambda: {s: fake(s) for s in pipeline.STAGES})
    monkeypatch.setattr(pipeline, "_print_summary", lambda *a, **k: None)
    config = load_config("configs/smoke.py", {"workdir": str(tmp_path), "pipeline.stop_after": "stage2"})
    pipeline.run(config, log=lambda m: None)
    (tmp_path / "stage2" / "stage.json").unlink()  # stage 2 "killed": checkpoint, no marker
    pipeline.run(config, log=lambda m: None)
    assert seen["stage2"]  # resumed from its checkpoint
    config.pipeline.rerun = "association"
    pipeline.run(config, log=lambda m: None)
    assert not seen["association"] and not seen["stage2"]  # both started over
    stale = tmp_path / "perception" / "stale.txt"  # a file the recomputed stage does not write
    stale.write_text("old")
    config.pipeline.rerun = "perception"
    pipeline.run(config, log=lambda m: None)
    assert not stale.exists() and not seen["perception"]  # a non-training stage starts clean


def test_benchmark_collects_a_run_and_summarizes_seeds(smoke_run):
    bench = load_experiment("benchmark_quality")
    entry = bench.collect(smoke_run[0])
    for key in ("pq_s", "miou", "mcov", "chamfer_l1_cm", "time_total", "input_raw_miou",
                "input_corrected_miou"):
        assert key in entry and np.isfinite(entry[key]), key
    assert 0 <= entry["input_raw_miou"] <= 100
    shifted = {k: v + 2.0 for k, v in entry.items()}
    table = bench.summarize({0: entry, 1: shifted})
    assert table["miou"]["mean"] == pytest.approx(entry["miou"] + 1.0)
    assert table["miou"]["std"] == pytest.approx(np.sqrt(2.0))  # sample std of x, x + 2
    md = bench.markdown({"room": table}, "honest", [0, 1])
    assert "| mIoU (path views) (%) |" in md and "± 1.4" in md
    # each thing class's own mCov (thin classes hide in the mean), in percent, as a row
    per_class = [k for k in entry if k.startswith("mcov_class_")]
    assert per_class and all(0 <= entry[k] <= 100 for k in per_class)
    assert f"| mCov of {per_class[0][len('mcov_class_'):]} (path views) (%) |" in md


def test_evaluate_refuses_a_scene_other_than_the_runs(smoke_run):
    from panrecon_jax.errors import UserInputError

    workdir = smoke_run[0]
    path = workdir / "scene_norm.json"
    saved = path.read_text()
    stored = json.loads(saved)
    assert len(stored["scene_sha256"]) == 64
    try:
        path.write_text(json.dumps({**stored, "scene_sha256": "0" * 64}))
        with pytest.raises(UserInputError, match="differs from the one the run was made from"):
            pipeline.evaluate(workdir, log=lambda s: None)
    finally:
        path.write_text(saved)


def test_scene_fingerprint_follows_poses_and_images():
    from panrecon_jax.data.load import load_scene

    scene = load_scene(load_config("configs/smoke.py"))
    base = pipeline.scene_fingerprint(scene)
    assert pipeline.scene_fingerprint(scene.select(range(scene.num_frames))) == base
    moved = scene.select(range(scene.num_frames))
    moved.c2w = moved.c2w.copy()
    moved.c2w[3, 0, 3] += 0.01
    assert pipeline.scene_fingerprint(moved) != base


def test_the_scene_box_trims_the_share_of_depth_returns_the_config_names(tmp_path):
    """data.box_trim_percent = 0 bounds the field by every return (a LiDAR's range limits
    them; the street's far end lay outside the trimmed box); the default drops outliers."""
    boxes = {}
    for trim in (0.05, 0.0):
        config = load_config("configs/smoke.py", {"workdir": str(tmp_path / f"t{trim}"),
                                                  "data.box_trim_percent": trim})
        r = pipeline.Run(config, log=lambda s: None)
        boxes[trim] = r.norm
        pts = r.scene.select(r.split[0]).points()
        stored = json.loads((r.dir / "scene_norm.json").read_text())
        assert np.allclose(stored["bounds_max"], r.norm.bounds_max)
        assert stored["box_trim_percent"] == trim and pipeline.stored_box_trim(r.dir) == trim
    cams = r.scene.select(r.split[0]).c2w[:, :3, 3]
    full_hi = np.maximum(pts.max(0), cams.max(0))
    assert np.allclose(boxes[0.0].bounds_max, full_hi)
    assert np.allclose(boxes[0.0].bounds_min, np.minimum(pts.min(0), cams.min(0)))
    assert (boxes[0.05].bounds_max <= full_hi + 1e-9).all()
    assert (boxes[0.05].bounds_max < full_hi - 1e-6).any()  # the default trimmed returns
    assert boxes[0.0].scale > boxes[0.05].scale
    # a workdir keeps the box its stages were made in: another trim is refused up front
    from panrecon_jax.validate import input_problems

    other = load_config("configs/smoke.py", {"workdir": str(tmp_path / "t0.05"),
                                             "data.box_trim_percent": 0.0})
    problems = input_problems(pipeline.Run(other, log=lambda s: None), ["stage1"])
    assert any("config.data.box_trim_percent=0.0, but" in p and "scene_norm.json" in p
               and "holds the scene box of 0.05" in p for p in problems), problems
    same = load_config("configs/smoke.py", {"workdir": str(tmp_path / "t0.05")})
    assert not [p for p in input_problems(pipeline.Run(same, log=lambda s: None), ["stage1"])
                if "box_trim" in p]
    legacy = tmp_path / "t0.05" / "scene_norm.json"  # made before the key was recorded
    record = json.loads(legacy.read_text())
    del record["box_trim_percent"]
    legacy.write_text(json.dumps(record))
    assert pipeline.stored_box_trim(legacy.parent) == 0.05


@pytest.mark.parametrize("trim", [-0.1, 50.0])
def test_a_box_trim_outside_0_to_50_percent_is_reported_before_any_stage(trim):
    from panrecon_jax.validate import config_problems

    assert not [p for p in config_problems(load_config("configs/smoke.py")) if "box_trim" in p]
    problems = config_problems(load_config("configs/smoke.py", {"data.box_trim_percent": trim}))
    assert any(f"config.data.box_trim_percent={trim!r}: expected a percentage" in p
               for p in problems), problems


def test_eval_traces_the_views_whose_export_renders_are_missing_in_their_place(smoke_run,
                                                                               tmp_path):
    """Views without the export's files are traced in eval (two at a time): each prediction
    is its own view's, the labels of the render the export wrote for it."""
    import shutil

    import trimesh

    from panrecon_jax import stages

    workdir, config = smoke_run[0], smoke_run[1]
    copy = tmp_path / "run"
    shutil.copytree(workdir, copy)
    r = pipeline.Run(load_config("configs/smoke.py", {"workdir": str(copy)}))
    test, thing = stages._test_scene(r), r.classes.thing_mask()
    params = stages._final_params(r)
    ply = read_labelled_ply(copy / "export" / "panoptic_mesh.ply")
    mesh = trimesh.Trimesh(ply["vertices"], ply["faces"], process=False)
    written = stages._view_predictions(r, params, test, thing, mesh)
    assert len(test.names) >= 3
    for name in test.names[0::2]:  # views 0, 2, ...: traced; 1, 3, ...: read
        for f in (copy / "export" / "renders").glob(f"{name}_*.png"):
            f.unlink()
    mixed = stages._view_predictions(r, params, test, thing, mesh)
    assert len(mixed) == len(written)
    for k, (a, b) in enumerate(zip(written, mixed)):
        for key in ("semantic", "instance"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"view {k} {key}")
    traced = [written[k]["semantic"].tobytes() for k in range(0, len(written), 2)]
    assert len(set(traced)) == len(traced) > 1  # the traced views differ: a swap would show
