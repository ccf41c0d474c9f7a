"""The training loop of one stage: progress, metrics.jsonl, atomic checkpoints, resume, NaN stop.

workdir_stage/ckpt/state.msgpack holds the whole TrainState (flax.serialization) and
ckpt/meta.json its step; both are written atomically. Running again on the same workdir
resumes from there and ends exactly where an uninterrupted run ends (the step's RNG and
schedules depend only on the step index). Metrics are pulled to the host every log_every
steps (and at checkpoints); a non-finite loss stops the run with the step range and leaves
the last good checkpoint in place.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from tqdm import tqdm

from panrecon_jax import workdir as wd
from panrecon_jax.config import class_registry
from panrecon_jax.field.model import add_label_branches, has_labels, init_field
from panrecon_jax.train import parallel
from panrecon_jax.train.batcher import TrainData
from panrecon_jax.train.state import TrainState, init_state
from panrecon_jax.train.step import make_train_step, optimizer_for, total_steps

CKPT = "ckpt/state.msgpack"
META = "ckpt/meta.json"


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


def sdf_init_plane(config, data: TrainData, norm) -> tuple[float, ...] | None:
    """The normalised ground plane a fresh SDF starts as (config.field.sdf_init), or None.

    "sphere": None. "ground_plane": config.field.ground_plane (n_x, n_y, n_z, height_m in
    world metres), or the plane estimated from data's depth when that is empty.
    """
    mode = str(config.field.sdf_init)
    if mode == "sphere":
        return None
    if mode != "ground_plane":
        raise ValueError(f"config.field.sdf_init must be 'sphere' or 'ground_plane', got {mode!r}")
    from panrecon_jax.data.ground import estimate_ground_plane, plane_to_normalized

    plane_m = tuple(config.field.ground_plane)
    if not plane_m:
        plane_m = estimate_ground_plane(data.depth, data.K, data.c2w)
    return plane_to_normalized(plane_m, norm.center, norm.scale)


def save_checkpoint(workdir_stage: str | Path, state: TrainState) -> None:
    """Write state atomically (state file first, then the meta that points at its step)."""
    workdir_stage = Path(workdir_stage)
    host = jax.device_get(state)
    wd.write_bytes(workdir_stage / CKPT, serialization.to_bytes(host))
    wd.write_json(workdir_stage / META, {"step": int(host.step)})


def load_checkpoint(workdir_stage: str | Path, template: TrainState) -> TrainState | None:
    """The saved state shaped like template, or None when there is no checkpoint."""
    path = Path(workdir_stage) / CKPT
    if not path.is_file():
        return None
    host = jax.device_get(template)
    try:
        state = serialization.from_bytes(host, path.read_bytes())
    except Exception as e:  # noqa: BLE001 - name the file whatever went wrong
        raise ValueError(f"{path}: checkpoint does not match this config's train state "
                         f"({type(e).__name__}: {e}); delete it to start over") from None
    _check_shapes(path, host, state)  # a changed grid or head must not slip by
    return state


def load_params(config, stage: int, workdir_stage: str | Path) -> dict:
    """Field params of a stage's last checkpoint (for meshing, export, evaluation).

    Only the params are restored, so a checkpoint whose optimiser state has another layout
    (written before a change of the optimiser's groups) still gives its field.
    """
    path = Path(workdir_stage) / CKPT
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint of stage {stage}")
    template = jax.device_get(initial_params(config, stage, init_params=None))
    try:
        saved = serialization.msgpack_restore(path.read_bytes())["params"]
        params = serialization.from_state_dict(template, saved)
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
          progress: bool = True) -> dict:
    """Train stage 1 or 2 on `data` (TrainData; stage 2 needs its labels) and return params.

    norm: SceneNorm of the scene. Resumes from workdir_stage's checkpoint when there is one.
    until_step: stop (with a checkpoint) at this step instead of the last (time-sliced runs,
    tests); a later call resumes. Raises NonFiniteLoss naming the step range on NaN / inf.
    """
    workdir_stage = Path(workdir_stage)
    total = total_steps(config, stage)
    end = total if until_step is None else min(int(until_step), total)
    registry = class_registry(config)
    if stage == 2 and not data.has_labels:
        raise ValueError("stage 2 training needs TrainData with semantic and instance labels "
                         "(TrainData.with_labels)")
    if stage == 1:  # stage 1 never sees labels, whatever data carries
        data = dataclasses.replace(data, semantic=None, instance=None, features=None)
    device_data = data.to_device(norm, thing_mask=registry.thing_mask() if stage == 2 else None,
                                 num_instances=int(config.field.max_instances))
    optimizer = optimizer_for(config, stage=stage)
    # the plane only shapes a fresh field's values; a checkpoint replaces them anyway
    plane = (sdf_init_plane(config, data, norm)
             if builds_fresh_field(config, stage, init_params)
             and not (workdir_stage / CKPT).is_file() else None)
    state = init_state(initial_params(config, stage, init_params=init_params, ground_plane=plane),
                       optimizer, int(config.seed))
    resumed = load_checkpoint(workdir_stage, state)
    if resumed is not None:
        state = jax.tree.map(jnp.asarray, resumed)
    # several devices: state and frames on all of them, the step splits the rays
    state, device_data = parallel.replicate((state, device_data),
                                            parallel.ray_mesh(parallel.num_devices(config)))
    start = int(state.step)
    if start >= end:
        return state.params
    step_fn = make_train_step(config, stage=stage)
    log_every = max(int(config.train.log_every), 1)
    ckpt_every = max(int(config.train.ckpt_every), 1)
    batch = int(config.train.batch_rays)
    metrics_path = workdir_stage / "metrics.jsonl"
    last_good, window, t_window, timed = start, [], time.perf_counter(), 0
    bar = tqdm(total=total, initial=start, desc=f"stage {stage}", disable=not progress,
               dynamic_ncols=True)
    try:
        for step in range(start + 1, end + 1):
            state, metrics = step_fn(state, device_data)
            window.append(metrics)
            if step == start + 1:  # the first call compiles: keep it out of rays/s
                jax.block_until_ready(metrics)
                t_window, timed = time.perf_counter(), -1
            timed += 1
            due_ckpt = step % ckpt_every == 0 or step == end
            if step % log_every == 0 or due_ckpt:
                records = jax.device_get(window)
                now = time.perf_counter()
                if not _finite(records):
                    bad = last_good + 1 + next(i for i, r in enumerate(records)
                                               if not np.isfinite(r["loss"]))
                    raise NonFiniteLoss(
                        f"stage {stage}: non-finite loss between step {last_good + 1} and "
                        f"{step} (first seen at step {bad}); the last good checkpoint in "
                        f"{workdir_stage / CKPT} is kept")
                mean = {k: float(np.mean([r[k] for r in records])) for k in records[0]}
                rate = batch * timed / max(now - t_window, 1e-9) if timed > 0 else 0.0
                rec = {"step": step, **mean, "rays_per_s": rate}
                wd.append_jsonl(metrics_path, rec)
                bar.set_postfix({k: f"{mean[k]:.3g}" for k in ("loss", "depth", "color",
                                                                 "sdf_near", "eikonal")
                                 if k in mean} | {"rays/s": f"{rate:.0f}"}, refresh=False)
                bar.update(step - last_good)
                last_good, window, t_window, timed = step, [], time.perf_counter(), 0
                if due_ckpt:
                    save_checkpoint(workdir_stage, state)
    finally:
        bar.close()
    return state.params
