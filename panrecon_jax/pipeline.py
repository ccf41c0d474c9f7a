"""The two-stage run over one workdir, stage by stage (docs/stages.md, docs/workdir.md).

stage1 (geometry) -> perception (2D labels) -> association -> stage2 (panoptic field) -> export -> eval.
A stage is skipped when its marker `<workdir>/<stage>/stage.json` exists (written last, after
all its outputs, with their sizes and sha256) and its outputs still match it, so re-running
the same command continues a killed run and recomputes a stage whose files were damaged.
Re-running a stage (`pipeline.rerun`) invalidates the stages after it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import shutil
import time
import warnings
from pathlib import Path
from typing import Callable

import ml_collections
import numpy as np

from panrecon_jax import compile_cache, profiling, validate
from panrecon_jax import workdir as wd
from panrecon_jax.config import (base_defaults, class_registry, complete_from_defaults,
                                 config_to_dict, set_key, workdir_of)
from panrecon_jax.data.scene import Scene, SceneNorm
from panrecon_jax.errors import UserInputError
from panrecon_jax.workdir_lock import WorkdirLock

STAGES = ("stage1", "perception", "association", "stage2", "export", "eval")
TRAINING_STAGES = ("stage1", "stage2")  # their checkpoints resume a damaged stage
# files a later step writes into a stage's folder: not that stage's outputs
WRITTEN_LATER = {"stage2": ("mesh.ply",), "eval": ("timings.json",)}


BOX_TRIM_KEY = "box_trim_percent"  # scene_norm.json: the data.box_trim_percent it was made with
OLD_BOX_TRIM_PERCENT = 0.05  # what every scene_norm.json without the key was made with


def stored_box_trim(workdir: str | Path) -> float | None:
    """The data.box_trim_percent of the run's stored scene box (None: no readable box yet;
    an unusable workdir is reported by its own check)."""
    path = Path(workdir) / "scene_norm.json"
    try:
        return float(wd.read_json(path).get(BOX_TRIM_KEY, OLD_BOX_TRIM_PERCENT))
    except (OSError, ValueError, AttributeError, TypeError):
        return None


class Run:
    """One run's config, workdir and lazily built shared inputs (scene, split, norm)."""

    def __init__(self, config: ml_collections.ConfigDict, *, log: Callable[[str], None] = print):
        self.config = config
        self.dir = workdir_of(config)
        self.log = log
        self.classes = class_registry(config)

    def path(self, *parts: str) -> Path:
        return self.dir.joinpath(*parts)

    @functools.cached_property
    def scene(self) -> Scene:
        from panrecon_jax.data.load import load_scene

        t0 = time.time()
        scene = load_scene(self.config)
        self.log(f"  scene {scene.name!r}: {scene.num_frames} frames of "
                 f"{scene.width}x{scene.height} ({time.time() - t0:.1f} s)")
        return scene

    @functools.cached_property
    def split(self) -> tuple[np.ndarray, np.ndarray]:
        return self.scene.split(int(self.config.data.test_every))

    @functools.cached_property
    def norm(self) -> SceneNorm:
        """The scene box: stored, or made from the training frames' depth and stored."""
        stored = self.stored_norm()
        if stored is not None:
            return stored
        # the training frames alone bound the field: held-out views must not shape it
        trim = float(self.config.data.box_trim_percent)
        norm = self.scene.select(self.split[0]).normalization(trim=trim)
        self.store_norm(norm)
        return norm

    def stored_norm(self) -> SceneNorm | None:
        """scene_norm.json's box, or None when there is none (or it is unreadable: said)."""
        path = self.path("scene_norm.json")
        if path.exists():
            try:
                return SceneNorm.from_json(wd.read_json(path))
            except (ValueError, KeyError, TypeError) as e:  # a pure function of the scene
                self.log(f"  {path} is unreadable ({e}): recomputed from the scene")
        return None

    def store_norm(self, norm: SceneNorm) -> None:
        """Write scene_norm.json: the box, the scene's fingerprint and the trim it was made with."""
        wd.write_json(self.path("scene_norm.json"),
                      {**norm.to_json(), "scene_sha256": scene_fingerprint(self.scene),
                       BOX_TRIM_KEY: float(self.config.data.box_trim_percent)})

    # ---- stage bookkeeping -------------------------------------------------------------
    def marker(self, stage: str) -> Path:
        return self.path(stage, "stage.json")

    def is_complete(self, stage: str, *, repair: bool = True) -> bool:
        """Its marker exists and every output the marker records is intact.

        A damaged stage (unreadable marker, an output missing or of another size / sha256)
        is said in a log line and, with `repair` (only under the workdir lock), its outputs
        are discarded (training stages: only the damaged files, the checkpoints resume it),
        so it is recomputed, never trusted. repair=False only looks.
        """
        if not self.marker(stage).exists():
            return False
        try:
            recorded = wd.read_json(self.marker(stage)).get("outputs", {})
        except (ValueError, AttributeError) as e:
            if repair:
                self.log(f"  {self.marker(stage)} is unreadable ({e}): stage {stage} runs again")
                self.marker(stage).unlink()
            return False
        folder = self.path(stage)
        damaged = sorted(rel for rel, want in recorded.items()
                         if not (folder / rel).is_file() or _file_record(folder / rel) != want)
        if not damaged:
            return True
        if not repair:
            return False
        self.log(f"  stage {stage}: {len(damaged)} output(s) missing or changed since it "
                 f"finished ({', '.join(damaged[:4])}{', ...' if len(damaged) > 4 else ''}): "
                 "recomputing it")
        if stage in TRAINING_STAGES:
            for rel in damaged:
                (folder / rel).unlink(missing_ok=True)
        else:
            shutil.rmtree(folder)
        self.marker(stage).unlink(missing_ok=True)
        return False

    def write_marker(self, stage: str, seconds: float) -> None:
        """<stage>/stage.json, written last: the seconds and the size and sha256 of every output."""
        folder = self.path(stage)
        skip = {"stage.json", *WRITTEN_LATER.get(stage, ())}
        outputs = {p.relative_to(folder).as_posix(): _file_record(p)
                   for p in sorted(folder.rglob("*")) if p.is_file()
                   and not p.name.startswith(".") and p.relative_to(folder).as_posix() not in skip}
        wd.write_json(self.marker(stage), {"stage": stage, "seconds": seconds,
                                           "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                           "outputs": outputs})

    def stage_seconds(self, stage: str) -> float | None:
        try:
            return float(wd.read_json(self.marker(stage))["seconds"])
        except (FileNotFoundError, ValueError, KeyError):
            return None


def scene_fingerprint(scene: Scene) -> str:
    """sha256 of what identifies a scene's frames: names, K, c2w, first rgb and depth frame.

    Stored in scene_norm.json, so re-evaluating a run against a scene its config now makes
    differently (a generator or loader changed) is refused instead of silently wrong.
    """
    h = hashlib.sha256("\n".join(scene.names).encode())
    for a in (np.round(scene.K, 6), np.round(scene.c2w, 6), np.asarray(scene.rgb[0]),
              np.asarray(scene.depth[0], np.float32)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _file_record(path: Path) -> dict:
    return {"size": path.stat().st_size, "sha256": wd.sha256_file(path)}


def _stage_fns() -> dict[str, Callable[[Run], None]]:
    from panrecon_jax import stages

    return {name: getattr(stages, f"run_{name}") for name in STAGES}


def _clear_stage(r: Run, stage: str) -> None:
    """Drop what a recomputed stage would otherwise resume from or leave stale.

    Training stages lose their checkpoints and metrics log; the other stages lose their
    folder (perception would otherwise find its done.json and return at once, and a file
    the new run does not write would stay behind and be recorded in its marker). An
    incomplete stage with nothing recomputed before it keeps everything: that is a killed
    run, which resumes.
    """
    if stage in TRAINING_STAGES:
        shutil.rmtree(r.path(stage, "ckpt"), ignore_errors=True)
        r.path(stage, "metrics.jsonl").unlink(missing_ok=True)
    else:
        shutil.rmtree(r.path(stage), ignore_errors=True)


def _write_config(run: Run) -> None:
    resolved = config_to_dict(run.config)
    path = run.path("config.json")
    if path.exists():
        try:
            old = wd.read_json(path)
        except ValueError as e:  # only a record of the last call's config: rewritten below
            run.log(f"  {e}: rewritten from this call's config")
            old = resolved
        changed = sorted(k for k in resolved if old.get(k) != resolved.get(k)
                         and k not in ("pipeline", "workdir"))
        if changed:
            run.log(f"  note: config groups {changed} differ from the run in {path}; completed "
                    "stages are kept (use --config.pipeline.rerun=<stage> to recompute)")
    wd.write_json(path, resolved)


def pending_stages(r: Run, rerun: list[str], stop_after: str, *,
                   repair: bool = True) -> list[str]:
    """The stages this call will run: incomplete, rerun, or after one that runs.

    repair: discard a damaged stage's outputs (Run.is_complete); only under the lock.
    """
    out = []
    for stage in STAGES:
        if out or stage in rerun or not r.is_complete(stage, repair=repair):
            out.append(stage)
        if stage == stop_after:
            break
    return out


def _rerun_list(config: ml_collections.ConfigDict) -> list[str]:
    return [s.strip() for s in str(config.pipeline.rerun).split(",") if s.strip()]


def checked_run(config: ml_collections.ConfigDict, *, log: Callable[[str], None] = print) -> Run:
    """The Run of `config` after checking the config and every input its pending stages read:
    one `UserInputError` lists all problems (validate.py)."""
    problems = validate.config_problems(config)
    r = None
    if not validate.blocks_inputs(problems):
        r = Run(config, log=log)
        # only looks: nothing in the workdir changes before the run holds its lock
        pending = pending_stages(r, _rerun_list(config), config.pipeline.stop_after,
                                 repair=False)
        if pending:
            problems += validate.input_problems(r, pending)
    validate.raise_if_any(problems, f"run {config.name!r}")
    return r


def run(config: ml_collections.ConfigDict, *, log: Callable[[str], None] = print) -> dict:
    """Run (or continue) every stage up to `pipeline.stop_after`; returns the eval metrics.

    Every bad input is reported before any stage starts (`checked_run`); one run at a time
    holds the workdir (its `.lock`, workdir_lock.py).
    """
    r = checked_run(config, log=log)
    compile_cache.enable(config, log=log)  # before the first stage compiles anything
    with WorkdirLock(r.dir, log=log):
        return _run_stages(r)


def _run_stages(r: Run) -> dict:
    config, log = r.config, r.log
    stop_after = config.pipeline.stop_after
    rerun = _rerun_list(config)
    pending = pending_stages(r, rerun, stop_after)
    _write_config(r)
    log(f"panrecon_jax: run {config.name!r} in {r.dir}")
    fns = _stage_fns()
    t_all = time.time()
    for i, stage in enumerate(STAGES):
        if stage not in pending:
            log(f"[{i + 1}/{len(STAGES)}] {stage}: complete, skipped "
                f"({r.stage_seconds(stage) or 0:.1f} s when it ran)")
        else:
            # recompute from scratch (no stale checkpoint) when asked or after an earlier
            # stage ran: later stages depend on its outputs
            if stage in rerun or stage != pending[0]:
                _clear_stage(r, stage)
            r.is_complete(stage)  # a damaged stage's outputs are discarded, never reused
            r.marker(stage).unlink(missing_ok=True)
            log(f"[{i + 1}/{len(STAGES)}] {stage} ...")
            t0 = time.time()
            with profiling.stage_trace(config, stage):  # config.pipeline.profile_dir
                fns[stage](r)
            seconds = time.time() - t0
            r.write_marker(stage, seconds)
            log(f"[{i + 1}/{len(STAGES)}] {stage}: done in {seconds:.1f} s")
        if stage == stop_after:
            break
    timings = {s: r.stage_seconds(s) for s in STAGES if r.stage_seconds(s) is not None}
    timings["total"] = float(sum(timings.values()))
    wd.write_json(r.path("eval", "timings.json"), timings)
    metrics = wd.read_json(r.path("eval", "metrics.json")) if r.path("eval", "metrics.json").exists() \
        else {}
    _print_summary(r, metrics, timings, time.time() - t_all)
    return metrics


def _print_summary(r: Run, metrics: dict, timings: dict, wall: float) -> None:
    log = r.log
    log(f"\nResults in {r.dir}/ (this call: {wall:.1f} s; stages: " +
        ", ".join(f"{k} {v:.0f} s" for k, v in timings.items() if k != "total") + ")")
    for rel in ("export/panoptic_mesh.ply", "export/panoptic.glb", "export/pointcloud.ply",
                "export/renders", "eval/metrics.json", "eval/report.md", "stage1/mesh.ply"):
        if r.path(rel).exists():
            log(f"  {r.path(rel)}")
    head = [("PQ^s", "pq_s"), ("SQ", "sq"), ("RQ", "rq"), ("mIoU", "miou"), ("mCov", "mcov"),
            ("Chamfer-L1 cm", "chamfer_l1_cm"), ("F@5cm", "fscore_5cm")]
    shown = [f"{name} {metrics[k]:.2f}" for name, k in head if isinstance(metrics.get(k), (int, float))]
    if shown:
        log("  " + " | ".join(shown) + (f"  (protocol: {metrics['protocol']})"
                                        if "protocol" in metrics else ""))
    elif r.path("stage1", "mesh_metrics.json").exists():
        m = wd.read_json(r.path("stage1", "mesh_metrics.json"))
        log("  stage-1 mesh: " + json.dumps(m))


# Keys whose value in runs made before the key existed differs from today's default: a stored
# config without them ran the old way (test views were volume-rendered before eval.render;
# stage 2 trained the geometry before train.stage2_frozen; renders marched at their [near,
# far] step before export.trace_step_voxels; renders took the heads' labels before
# export.render_labels).
OLD_RUN_VALUES = {"eval.render": "volume", "data.synthetic.sensor": "clean",
                  "train.stage2_frozen": False, "export.trace_step_voxels": 0.0,
                  "export.render_labels": "field", "association.mask_band_cells": 0.0}


def same_scene(workdir: str | Path, scene: Scene) -> bool | None:
    """Whether `scene` is the one the run in workdir was made from (its stored fingerprint);
    None when the run kept no fingerprint (older runs)."""
    path = Path(workdir) / "scene_norm.json"
    stored = wd.read_json(path).get("scene_sha256") if path.is_file() else None
    return None if stored is None else stored == scene_fingerprint(scene)


def _check_same_scene(r: Run) -> None:
    """Refuse to re-score a run against a scene its config no longer makes (fingerprint)."""
    same = same_scene(r.dir, r.scene)
    if same is None:
        r.log(f"  warning: {r.path('scene_norm.json')} has no scene fingerprint (a run from "
              "before it was kept): cannot check that the scene is the one the run was made from")
    elif not same:
        raise UserInputError([f"{r.dir}: the scene its config.json makes today differs from "
                              f"the one the run was made from (frames, poses or images "
                              f"changed, e.g. a generator or loader update); re-run the "
                              f"pipeline instead of re-evaluating"])


def _stored_config(workdir: str | Path) -> tuple[ml_collections.ConfigDict, list[str]]:
    """(<workdir>/config.json completed from configs/base.py, the dotted keys it lacked)."""
    path = Path(workdir) / "config.json"
    config, filled = complete_from_defaults(wd.read_json(path), base_defaults())
    config.workdir = str(workdir)
    if filled:
        warnings.warn(f"{path} lacks {len(filled)} config keys (a run from an older version): "
                      f"they take today's defaults from configs/base.py: {filled}", stacklevel=3)
    return config, filled


def load_run_config(workdir: str | Path) -> ml_collections.ConfigDict:
    """The resolved config a run wrote to <workdir>/config.json (for re-evaluation), with the
    keys it lacks taken from configs/base.py and named in a warning."""
    return _stored_config(workdir)[0]


def evaluate(workdir: str | Path, *, protocol: str | None = None, render: str | None = None,
             log: Callable[[str], None] = print) -> dict:
    """Re-run the eval stage of an existing run (needs its stage2 and export outputs)."""
    config, filled = _stored_config(workdir)
    for key in filled:
        if key in OLD_RUN_VALUES:
            set_key(config, key, OLD_RUN_VALUES[key])
            log(f"  {key} = {OLD_RUN_VALUES[key]!r}: how runs without the key worked")
    if protocol:
        config.eval.protocol = protocol
    if render:
        config.eval.render = render
    r = Run(config, log=log)
    _check_same_scene(r)
    with WorkdirLock(r.dir, log=log):
        for stage in ("stage2", "export"):
            if not r.is_complete(stage):
                raise FileNotFoundError(f"{r.marker(stage)}: stage {stage!r} of the run in "
                                        f"{workdir} is not complete; run "
                                        "experiments/reconstruct.py first")
        t0 = time.time()
        _stage_fns()["eval"](r)
        r.write_marker("eval", time.time() - t0)
    return wd.read_json(r.path("eval", "metrics.json"))
