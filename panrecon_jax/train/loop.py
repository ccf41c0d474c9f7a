"""The training loop of one stage: progress, metrics.jsonl, atomic checkpoints, resume, NaN stop.

workdir_stage/ckpt/<step>.state.msgpack holds the whole TrainState (flax.serialization:
params, Adam state, step, base key) every train.ckpt_every steps or train.ckpt_every_s
seconds, whichever comes first, and at the end; ckpt/meta.json records the newest step and
each kept file's sha256. Both are written atomically; the newest KEEP checkpoints are kept.
Running again on the same workdir resumes from the newest intact checkpoint (a damaged one,
by its sha256 or its msgpack, is moved aside with a log line and the one before is used; none
left: the stage starts over) and ends bit-identical to an uninterrupted run: the step's RNG,
hence its ray batch (batcher.sample_batch, or sample_batch_host for frames kept on the host,
the same rays), is fold_in(PRNGKey(seed), step) and the schedules run on the step, so the
state is the whole position of the run. Metrics are pulled
to the host every log_every steps and before every checkpoint, so a checkpoint is never of a
non-finite state; a non-finite loss stops the run naming the step and the last checkpoint.
With config.train.distributed (train/distributed.py) every process trains and process 0 alone
writes the metrics and checkpoints; the others wait for it at the resume and at the end.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from tqdm import tqdm

from panrecon_jax import profiling, workdir as wd
from panrecon_jax.config import class_registry
from panrecon_jax.data.scene import LazyFrames
from panrecon_jax.field.model import add_label_branches, has_labels, init_field
from panrecon_jax.train import distributed, parallel
from panrecon_jax.train.batcher import (TrainData, depth_rays, frames_on_host,
                                        sample_batch_host)
from panrecon_jax.train.state import TrainState, init_state
from panrecon_jax.train.step import host_batch_key, make_train_step, optimizer_for, total_steps

CKPT_DIR = "ckpt"
META = "ckpt/meta.json"
LEGACY_CKPT = "state.msgpack"  # the single checkpoint of runs written before <step>.state.msgpack
KEEP = 2  # checkpoints kept: the newest, and the one before in case the newest is damaged


class NonFiniteLoss(FloatingPointError):
    """The loss became NaN or inf; the message names the step range."""


def initial_params(config, stage: int, *, init_params: dict | None = None,
                   ground_plane: tuple[float, ...] | None = None) -> dict:
    """Stage 1: a fresh field. Stage 2: init_params (stage 1's) with label branches added,
    or a fresh labelled field when config.train.stage2_init == 'scratch' or none given.
    ground_plane: the normalised plane a fresh SDF starts as (sdf_init_plane), else a sphere."""
    key = jax.random.PRNGKey(int(config.seed))
    labels = stage == 2
    num_classes = class_registry(config).num_classes if labels else 0
    if builds_fresh_field(config, stage, init_params):
        return init_field(key, config.field, num_classes=num_classes,
                          num_instances=int(config.field.max_instances), labels=labels,
                          ground_plane=ground_plane)
    if labels and not has_labels(init_params):
        return add_label_branches(jax.random.fold_in(key, 2), init_params, config.field,
                                  num_classes=num_classes,
                                  num_instances=int(config.field.max_instances))
    return init_params


def builds_fresh_field(config, stage: int, init_params: dict | None) -> bool:
    """Whether initial_params makes a new field (not stage 1's with label branches added)."""
    return init_params is None or (stage == 2 and config.train.stage2_init == "scratch")


def sdf_init_plane(config, data: TrainData, norm, mesh=None) -> tuple[float, ...] | None:
    """The normalised ground plane a fresh SDF starts as (config.field.sdf_init), or None.

    "sphere": None. "ground_plane": config.field.ground_plane (n_x, n_y, n_z, height_m in
    world metres), or the plane estimated from data's depth when that is empty (a multi-host
    run over `mesh`: from every process's points of its own frames, the same plane).
    """
    mode = str(config.field.sdf_init)
    if mode == "sphere":
        return None
    if mode != "ground_plane":
        raise ValueError(f"config.field.sdf_init must be 'sphere' or 'ground_plane', got {mode!r}")
    from panrecon_jax.data.ground import (estimate_ground_plane, fit_ground_plane,
                                          ground_points, plane_to_normalized)

    plane_m = tuple(config.field.ground_plane)
    if not plane_m and parallel.frames_split(config, mesh):
        own = distributed.own_frames(data.num_frames, mesh)
        pts = ground_points(data.depth[own], data.K[own], data.c2w[own])
        plane_m = fit_ground_plane(distributed.gathered_rows(pts, data.num_frames, mesh),
                                   data.c2w)
    elif not plane_m:
        plane_m = estimate_ground_plane(data.depth, data.K, data.c2w)
    return plane_to_normalized(plane_m, norm.center, norm.scale)


def checkpoint_files(workdir_stage: str | Path) -> list[Path]:
    """The stage's checkpoint files, newest first (temporary and moved-aside ones excluded)."""
    folder = Path(workdir_stage) / CKPT_DIR
    files = sorted((p for p in folder.glob("*.state.msgpack") if not p.name.startswith(".")),
                   reverse=True)  # zero-padded steps: name order is step order
    legacy = folder / LEGACY_CKPT
    return files + ([legacy] if legacy.is_file() else [])


def save_checkpoint(workdir_stage: str | Path, state: TrainState) -> Path:
    """Write state atomically as ckpt/<step>.state.msgpack, then the meta recording its sha256;
    drop all but the newest KEEP. Returns the checkpoint's path."""
    folder = Path(workdir_stage) / CKPT_DIR
    host = jax.device_get(state)
    blob = serialization.to_bytes(host)
    path = folder / f"{int(host.step):08d}.state.msgpack"
    wd.write_bytes(path, blob)
    kept = checkpoint_files(workdir_stage)[:KEEP]
    recorded = (_read_meta(workdir_stage, log=None) or {}).get("sha256", {})
    sha = {p.name: recorded[p.name] for p in kept if p.name in recorded}
    sha[path.name] = hashlib.sha256(blob).hexdigest()
    wd.write_json(Path(workdir_stage) / META, {"step": int(host.step), "file": path.name,
                                                "sha256": sha})
    for old in checkpoint_files(workdir_stage)[KEEP:]:
        old.unlink(missing_ok=True)
    return path


def _read_meta(workdir_stage: str | Path, log: Callable[[str], None] | None) -> dict | None:
    """ckpt/meta.json, or None when missing or unreadable (said in a log line)."""
    path = Path(workdir_stage) / META
    if not path.is_file():
        return None
    try:
        meta = wd.read_json(path)
        if isinstance(meta, dict) and isinstance(meta.get("sha256", {}), dict):
            return meta
        problem = "not a checkpoint meta object"
    except ValueError as e:
        problem = str(e)
    if log:
        log(f"  {path} is unreadable ({problem}): checking the checkpoints by their msgpack alone")
    return None


def _restore_raw(path: Path, meta: dict | None) -> tuple[dict | None, str | None]:
    """(msgpack state dict, None) of an intact checkpoint, or (None, what is wrong with it)."""
    blob = path.read_bytes()
    recorded = (meta or {}).get("sha256", {}).get(path.name)
    if recorded is not None and hashlib.sha256(blob).hexdigest() != recorded:
        return None, f"its sha256 differs from the one in {META}"
    try:
        return serialization.msgpack_restore(blob), None
    except Exception as e:  # noqa: BLE001 - truncated or garbled msgpack: damaged, whatever it says
        return None, f"unreadable msgpack ({type(e).__name__}: {e})"


def _as_state(path: Path, host, raw: dict):
    """The restored pytree shaped like host; a checkpoint of another config is an error."""
    try:
        state = serialization.from_state_dict(host, raw)
    except Exception as e:  # noqa: BLE001 - name the file whatever went wrong
        raise ValueError(f"{path}: checkpoint does not match this config's train state "
                         f"({type(e).__name__}: {e}); delete it to start over") from None
    _check_shapes(path, host, state)  # a changed grid or head must not slip by
    return state


def _set_aside(path: Path) -> tuple[Path, list[str]]:
    """Rename a damaged checkpoint to .<name>.damaged and delete the stage's earlier damaged
    files (one is kept for a post-mortem); returns (new path, names deleted)."""
    aside = path.with_name(f".{path.name}.damaged")
    earlier = sorted(p for p in path.parent.glob(".*.damaged") if p != aside)
    path.replace(aside)
    for old in earlier:
        old.unlink(missing_ok=True)
    return aside, [p.name for p in earlier]


def load_newest_intact(workdir_stage: str | Path, template: TrainState, *,
                       log: Callable[[str], None] = tqdm.write) -> tuple[TrainState, Path] | None:
    """(state shaped like template, its path) of the newest intact checkpoint, or None.

    A damaged checkpoint is renamed to .<name>.damaged with a log line and the one before is
    tried; an intact one that does not fit the config raises ValueError (not a fallback).
    Only the newest damaged file is kept per stage (older ones, of this or an earlier resume,
    are deleted), so repeated damage does not fill the disk.
    """
    host = jax.device_get(template)
    meta = _read_meta(workdir_stage, log)
    damaged = False
    for path in checkpoint_files(workdir_stage):
        raw, problem = _restore_raw(path, meta)
        if problem is None:
            if damaged:
                log(f"  resuming stage from the previous checkpoint {path}")
            return _as_state(path, host, raw), path
        if damaged:  # an older one is damaged too: the newer damaged file kept is enough
            path.unlink()
            log(f"  checkpoint {path} is damaged ({problem}) too: deleted")
            continue
        aside, dropped = _set_aside(path)
        damaged = True
        log(f"  checkpoint {path} is damaged ({problem}): moved aside to {aside.name}")
        if dropped:
            log(f"  deleted the earlier damaged checkpoints {dropped}")
    if damaged:
        log(f"  no intact checkpoint left in {Path(workdir_stage) / CKPT_DIR}: the stage starts "
            "over from step 0")
    return None


def load_checkpoint(workdir_stage: str | Path, template: TrainState) -> TrainState | None:
    """The newest intact saved state shaped like template, or None when there is none."""
    found = load_newest_intact(workdir_stage, template)
    return None if found is None else found[0]


def load_params(config, stage: int, workdir_stage: str | Path) -> dict:
    """Field params of a stage's newest checkpoint (for meshing, export, evaluation).

    Only the params are restored, so a checkpoint whose optimiser state has another layout
    (written before a change of the optimiser's groups) still gives its field. A damaged
    newest checkpoint is an error here, never a silent fall back to older params.
    """
    files = checkpoint_files(workdir_stage)
    if not files:
        raise FileNotFoundError(f"{Path(workdir_stage) / CKPT_DIR}: no checkpoint of stage {stage}")
    path = files[0]
    raw, problem = _restore_raw(path, _read_meta(workdir_stage, log=tqdm.write))
    if problem is not None:
        raise ValueError(f"{path}: checkpoint of stage {stage} is damaged ({problem}); run the "
                         "same command again to recompute the stage")
    # shapes only: tracing the init is enough, compiling it (seconds) is not needed
    template = jax.eval_shape(lambda: initial_params(config, stage, init_params=None))
    try:
        params = serialization.from_state_dict(template, raw["params"])
    except Exception as e:  # noqa: BLE001 - name the file whatever went wrong
        raise ValueError(f"{path}: checkpoint params do not match this config's field "
                         f"({type(e).__name__}: {e}); delete it to start over") from None
    _check_shapes(path, template, params)
    return params


def _check_shapes(path: Path, template, restored) -> None:
    """from_bytes / from_state_dict keep the saved shapes: refuse ones the config does not make."""
    want = jax.tree_util.tree_flatten_with_path(template)[0]
    got = jax.tree_util.tree_leaves(restored)
    bad = [f"{jax.tree_util.keystr(k)}: saved {np.shape(g)}, config {np.shape(w)}"
           for (k, w), g in zip(want, got) if np.shape(w) != np.shape(g)]
    if bad:
        raise ValueError(f"{path}: checkpoint shapes differ from this config's train state "
                         f"({'; '.join(bad[:3])}); delete it to start over")


def _finite(records: list[dict]) -> bool:
    return all(np.isfinite(r["loss"]) for r in records)


def train(config, stage: int, data: TrainData, norm, workdir_stage: str | Path, *,
          init_params: dict | None = None, until_step: int | None = None,
          progress: bool = True, log: Callable[[str], None] = tqdm.write) -> dict:
    """Train stage 1 or 2 on `data` (TrainData; stage 2 needs its labels) and return params.

    norm: SceneNorm of the scene. Resumes from workdir_stage's newest intact checkpoint.
    until_step: stop (with a checkpoint) at this step instead of the last (time-sliced runs,
    tests); a later call resumes. Raises NonFiniteLoss naming the step and the last
    checkpoint on NaN / inf. log: where resume and damaged-checkpoint lines go.
    """
    distributed.initialize(config)  # before any JAX computation (a no-op unless distributed)
    primary = distributed.is_primary()
    if not primary:  # one voice: process 0 logs, shows progress and writes
        log, progress = (lambda line: None), False
    workdir_stage = Path(workdir_stage)
    total = total_steps(config, stage)
    end = total if until_step is None else min(int(until_step), total)
    registry = class_registry(config)
    if stage == 2 and not data.has_labels:
        raise ValueError("stage 2 training needs TrainData with semantic and instance labels "
                         "(TrainData.with_labels)")
    if stage == 2 and bool(config.train.stage2_frozen) and builds_fresh_field(config, 2,
                                                                               init_params):
        raise ValueError("config.train.stage2_frozen keeps stage 1's geometry fixed: stage 2 "
                         "needs stage 1's params (init_params), or set stage2_frozen=False")
    if stage == 1:  # stage 1 never sees labels, whatever data carries
        data = dataclasses.replace(data, semantic=None, instance=None, features=None)
    n_depth = depth_rays(config)
    balance = (float(config.train.semantic_class_balance),
               float(config.train.semantic_class_weight_max))
    thing_mask = registry.thing_mask() if stage == 2 else None
    mesh = parallel.ray_mesh(parallel.num_devices(config))
    # what the checks and the draws read from every frame (a multi-host process: its own)
    summary_of = (functools.partial(distributed.frame_summary, data, mesh)
                  if parallel.frames_split(config, mesh) else data.summary)
    summary = summary_of(num_classes=len(registry.thing_mask()),
                         counts=balance[0] > 0 and data.has_labels, depth_pixels=n_depth > 0)
    if n_depth > 0 and not len(summary.depth_pixels):
        raise ValueError(f"config.train.depth_ray_share={config.train.depth_ray_share} draws "
                         "rays from the pixels with depth, but no training frame has depth")
    host_data = data.host_arrays(norm, thing_mask=thing_mask,
                                 num_instances=int(config.field.max_instances),
                                 depth_pixels=n_depth > 0, class_balance=balance,
                                 summary=summary)
    if host_data.class_weight is not None:
        log("  stage 2: semantic loss class weights " + ", ".join(
            f"{name} {w:.2f}" for name, w in zip(registry.names, host_data.class_weight[1:])))
    optimizer = optimizer_for(config, stage=stage)
    state = init_state(initial_params(config, stage, init_params=init_params), optimizer,
                       int(config.seed))
    with distributed.primary_first("resume"):  # process 0 may set damaged checkpoints aside
        resumed = load_newest_intact(workdir_stage, state, log=log)
    last_ckpt = None if resumed is None else (resumed[1], int(resumed[0].step))
    if resumed is not None:
        state = jax.tree.map(jnp.asarray, resumed[0])
        log(f"  stage {stage}: resuming at step {last_ckpt[1]} from {last_ckpt[0]}")
    elif builds_fresh_field(config, stage, init_params):
        # the plane only shapes a fresh field's values (same shapes as the template above)
        plane = sdf_init_plane(config, data, norm, mesh)
        if plane is not None:
            state = init_state(initial_params(config, stage, init_params=init_params,
                                              ground_plane=plane), optimizer, int(config.seed))
    # several devices: the state on all of them, the frames too (or split over the processes
    # when distributed); the step splits the rays
    # long scenes: the frames stay on the host and each step's rays are gathered there
    on_host = frames_on_host(config, data.frame_gib)
    if on_host and any(isinstance(a, LazyFrames) for a in (data.rgb, data.depth,
                                                           data.semantic, data.instance)):
        raise ValueError("TrainData with lazy frame stacks (a multi-host run's) cannot stay "
                         "on the host: read them with TrainData.from_scene(cache_dir=...)")
    state, device_data = parallel.place(config, state,
                                        host_data.without_frames() if on_host else host_data,
                                        mesh)
    start = int(state.step)
    if start >= end:
        return state.params
    step_fn = make_train_step(config, stage=stage)
    log_every = max(int(config.train.log_every), 1)
    ckpt_every = max(int(config.train.ckpt_every), 1)
    ckpt_every_s = float(config.train.ckpt_every_s)
    nan_at = int(config.train.debug_nan_at_step)
    batch = int(config.train.batch_rays)
    if on_host:
        log(f"  stage {stage}: {data.frame_gib:.2f} GiB of training frames stay on the host "
            f"(config.train.device_frames_gib={config.train.device_frames_gib}); each step's "
            "rays are gathered there")
    # a host copy: the state, its key included, is donated to each step
    base_key = jax.device_get(state.key) if on_host else None
    metrics_path = workdir_stage / "metrics.jsonl"
    if primary:
        _drop_records_after(metrics_path, start)  # steps a killed run logged past its checkpoint
    last_good, window, t_window, timed = start, [], time.perf_counter(), 0
    t_ckpt = time.monotonic()
    bar = tqdm(total=total, initial=start, desc=f"stage {stage}", disable=not progress,
               dynamic_ncols=True)
    # steady-state steps only: the first step compiles (config.pipeline.profile_dir)
    trace = profiling.StepWindow(config, stage, first=start + 2, enabled=primary)
    try:
        for step in range(start + 1, end + 1):
            if step == nan_at:  # testing hook: the loss of this step is NaN
                state = state._replace(params=jax.tree.map(lambda x: x * jnp.nan, state.params))
            # the rays the step would draw at state.step
            rays = (sample_batch_host(data, norm, host_batch_key(base_key, step - 1), batch,
                                      n_depth) if on_host else None)
            with trace.step(step):
                state, metrics = step_fn(state, device_data, rays)
            trace.done(step, metrics)
            window.append(metrics)
            if step == start + 1:  # the first call compiles: keep it out of rays/s
                jax.block_until_ready(metrics)
                t_window, timed = time.perf_counter(), -1
            timed += 1
            due_ckpt = (step % ckpt_every == 0 or step == end
                        or 0 < ckpt_every_s <= time.monotonic() - t_ckpt)
            if step % log_every == 0 or due_ckpt:
                records = jax.device_get(window)
                now = time.perf_counter()
                if not _finite(records):
                    bad = last_good + 1 + next(i for i, r in enumerate(records)
                                               if not np.isfinite(r["loss"]))
                    raise NonFiniteLoss(
                        f"stage {stage}: non-finite loss at step {bad} (checked between step "
                        f"{last_good + 1} and {step}); " + (
                            f"the last finite checkpoint, step {last_ckpt[1]}, is kept in "
                            f"{last_ckpt[0]}" if last_ckpt else
                            f"no checkpoint was written yet in {workdir_stage / CKPT_DIR}"))
                mean = {k: float(np.mean([r[k] for r in records])) for k in records[0]}
                rate = batch * timed / max(now - t_window, 1e-9) if timed > 0 else 0.0
                rec = {"step": step, **mean, "rays_per_s": rate}
                if primary:
                    wd.append_jsonl(metrics_path, rec)
                bar.set_postfix({k: f"{mean[k]:.3g}" for k in ("loss", "depth", "color",
                                                                 "sdf_near", "eikonal")
                                 if k in mean} | {"rays/s": f"{rate:.0f}"}, refresh=False)
                bar.update(step - last_good)
                last_good, window, t_window, timed = step, [], time.perf_counter(), 0
                if due_ckpt:
                    last_ckpt = (save_checkpoint(workdir_stage, state) if primary else
                                 workdir_stage / CKPT_DIR / f"{step:08d}.state.msgpack", step)
                    t_ckpt = time.monotonic()
    finally:
        bar.close()
        trace.close()
    distributed.barrier(f"stage {stage} trained")  # the others wait for the last checkpoint
    return state.params


def _drop_records_after(metrics_path: Path, step: int) -> None:
    """Rewrite metrics.jsonl without records past `step`, so a resumed log has no repeats."""
    if not metrics_path.is_file():
        return
    kept = "".join(json.dumps(r) + "\n" for r in wd.read_jsonl(metrics_path)
                   if r.get("step", 0) <= step)
    if kept != metrics_path.read_text():  # also drops a torn last line a kill left
        wd.write_bytes(metrics_path, kept.encode())
