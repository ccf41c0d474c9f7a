"""The two-stage run over one workdir, stage by stage (DESIGN sections 1 and 8).

stage1 (geometry) -> perception (2D labels) -> association -> stage2 (panoptic field) -> export -> eval.
A stage is skipped when its marker `<workdir>/<stage>/stage.json` exists (written last, after
all its outputs, with their sizes and sha256) and its outputs still match it, so re-running
the same command continues a killed run and recomputes a stage whose files were damaged.
Re-running a stage (`pipeline.rerun`) invalidates the stages after it.
"""

from __future__ import annotations

import functools
import json
import shutil
import time
from pathlib import Path
from typing import Callable

import ml_collections
import numpy as np

from panrecon_jax import workdir as wd
from panrecon_jax.config import class_registry, config_to_dict, workdir_of
from panrecon_jax.data.scene import Scene, SceneNorm

STAGES = ("stage1", "perception", "association", "stage2", "export", "eval")
TRAINING_STAGES = ("stage1", "stage2")  # their checkpoints resume a damaged stage
# files a later step writes into a stage's folder: not that stage's outputs
WRITTEN_LATER = {"stage2": ("mesh.ply",), "eval": ("timings.json",)}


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
        path = self.path("scene_norm.json")
        if path.exists():
            try:
                return SceneNorm.from_json(wd.read_json(path))
            except (ValueError, KeyError, TypeError) as e:  # a pure function of the scene
                self.log(f"  {path} is unreadable ({e}): recomputed from the scene")
        norm = self.scene.normalization()
        wd.write_json(path, norm.to_json())
        return norm

    # ---- stage bookkeeping -------------------------------------------------------------
    def marker(self, stage: str) -> Path:
        return self.path(stage, "stage.json")

    def is_complete(self, stage: str) -> bool:
        """Its marker exists and every output the marker records is intact.

        A damaged stage (unreadable marker, an output missing or of another size / sha256)
        is said in a log line and its outputs are discarded (training stages: only the
        damaged files, the checkpoints resume it), so it is recomputed, never trusted.
        """
        if not self.marker(stage).exists():
            return False
        try:
            recorded = wd.read_json(self.marker(stage)).get("outputs", {})
        except (ValueError, AttributeError) as e:
            self.log(f"  {self.marker(stage)} is unreadable ({e}): stage {stage} runs again")
            self.marker(stage).unlink()
            return False
        folder = self.path(stage)
        damaged = sorted(rel for rel, want in recorded.items()
                         if not (folder / rel).is_file() or _file_record(folder / rel) != want)
        if not damaged:
            return True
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


def _file_record(path: Path) -> dict:
    return {"size": path.stat().st_size, "sha256": wd.sha256_file(path)}


def _stage_fns() -> dict[str, Callable[[Run], None]]:
    from panrecon_jax import stages

    return {name: getattr(stages, f"run_{name}") for name in STAGES}


def _clear_training_state(r: Run, stage: str) -> None:
    """Drop a stage's checkpoint and metrics log, so a recomputed stage starts over.

    An incomplete stage with nothing recomputed before it keeps them: that is a killed run,
    which resumes from its last checkpoint.
    """
    shutil.rmtree(r.path(stage, "ckpt"), ignore_errors=True)
    r.path(stage, "metrics.jsonl").unlink(missing_ok=True)


def _write_config(run: Run) -> None:
    resolved = config_to_dict(run.config)
    path = run.path("config.json")
    if path.exists():
        old = wd.read_json(path)
        changed = sorted(k for k in resolved if old.get(k) != resolved.get(k)
                         and k not in ("pipeline", "workdir"))
        if changed:
            run.log(f"  note: config groups {changed} differ from the run in {path}; completed "
                    "stages are kept (use --config.pipeline.rerun=<stage> to recompute)")
    wd.write_json(path, resolved)


def run(config: ml_collections.ConfigDict, *, log: Callable[[str], None] = print) -> dict:
    """Run (or continue) every stage up to `pipeline.stop_after`; returns the eval metrics."""
    stop_after = config.pipeline.stop_after
    if stop_after and stop_after not in STAGES:
        raise ValueError(f"config.pipeline.stop_after={stop_after!r}: expected one of {STAGES}")
    rerun = [s.strip() for s in str(config.pipeline.rerun).split(",") if s.strip()]
    unknown = [s for s in rerun if s not in STAGES]
    if unknown:
        raise ValueError(f"config.pipeline.rerun names unknown stages {unknown}; stages: {STAGES}")
    r = Run(config, log=log)
    r.dir.mkdir(parents=True, exist_ok=True)
    _write_config(r)
    log(f"panrecon_jax: run {config.name!r} in {r.dir}")
    fns = _stage_fns()
    invalidated = False
    t_all = time.time()
    for i, stage in enumerate(STAGES):
        if r.is_complete(stage) and stage not in rerun and not invalidated:
            log(f"[{i + 1}/{len(STAGES)}] {stage}: complete, skipped "
                f"({r.stage_seconds(stage) or 0:.1f} s when it ran)")
        else:
            if stage in rerun or invalidated:  # recompute from scratch: no stale checkpoint
                _clear_training_state(r, stage)
            r.is_complete(stage)  # a damaged stage's outputs are discarded, never reused
            r.marker(stage).unlink(missing_ok=True)
            invalidated = True  # later stages depend on this one's outputs
            log(f"[{i + 1}/{len(STAGES)}] {stage} ...")
            t0 = time.time()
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


def load_run_config(workdir: str | Path) -> ml_collections.ConfigDict:
    """The resolved config a run wrote to <workdir>/config.json (for re-evaluation)."""
    path = Path(workdir) / "config.json"
    config = ml_collections.ConfigDict(wd.read_json(path))
    config.workdir = str(workdir)
    return config


def evaluate(workdir: str | Path, *, protocol: str | None = None, render: str | None = None,
             log: Callable[[str], None] = print) -> dict:
    """Re-run the eval stage of an existing run (needs its stage2 and export outputs)."""
    config = load_run_config(workdir)
    if protocol:
        config.eval.protocol = protocol
    if render or "render" not in config.eval:  # runs from before the switch were volume-rendered
        config.eval.render = render or "volume"
    r = Run(config, log=log)
    for stage in ("stage2", "export"):
        if not r.is_complete(stage):
            raise FileNotFoundError(f"{r.marker(stage)}: stage {stage!r} of the run in {workdir} "
                                    "is not complete; run experiments/reconstruct.py first")
    t0 = time.time()
    _stage_fns()["eval"](r)
    r.write_marker("eval", time.time() - t0)
    return wd.read_json(r.path("eval", "metrics.json"))
