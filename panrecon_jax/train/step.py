"""The jitted, donating train step: batch sampling, rendering, losses, gradient and update.

One jit region holds everything; the state is donated; the step's RNG is
fold_in(state.key, state.step), so a resumed run draws exactly what an uninterrupted one
does. Learning-rate schedules run on state.step inside optax, never as Python floats.
Stage 1: depth, SDF (near / far), eikonal, colour. Stage 2 adds semantic, instance and
feature losses on DETACHED rendering weights (field/model.py), so labels do not bend
geometry; with train.stage2_frozen it keeps stage 1's geometry and colour fixed and has the
label losses only (model.render_label_rays: no SDF gradient, no colour). The instance
loss follows config.association.method: cross-entropy to the global
ids (graph, tracking, gt_boxes); for linear_assignment, cross-entropy to the slots each
batch's per-frame masks are Hungarian-matched to (scipy on the host via jax.pure_callback,
fixed shapes: up to one mask per ray; association/linear_assignment.py); for contrastive, a
supervised-contrastive loss on the head's outputs as an embedding (field/losses.py).

SDF-loss units (field/losses.py): the field's normalised SDF is multiplied by the scene
scale and compared in metres with b = (D - t) * |ray| (along-ray metric distance).
Samples more than tau behind the observed surface carry no SDF loss (ours): there b is no
bound on the SDF, and the paper's free-space branch would wrongly push it below b.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from panrecon_jax.association.associate import PER_FRAME_METHODS
from panrecon_jax.association.linear_assignment import hungarian_slots
from panrecon_jax.field import losses
from panrecon_jax.field.model import (FieldSpec, render_label_rays, render_rays,
                                      sdf_and_grad)
from panrecon_jax.field.rays import metres_per_t
from panrecon_jax.field.render import interval_midpoints, inv_s
from panrecon_jax.train import parallel
from panrecon_jax.train.batcher import DeviceData, depth_rays, sample_batch
from panrecon_jax.train.state import TrainState, make_optimizer

TRACES: collections.Counter = collections.Counter()  # traces of the step body, per stage
# train keys that only the loop reads (cadence, testing hook): changing them reuses the step
LOOP_ONLY_KEYS = ("log_every", "ckpt_every", "ckpt_every_s", "debug_nan_at_step",
                  "device_frames_gib")
LOSS_KEYS = ("depth", "sdf_near", "sdf_far", "eikonal", "color", "semantic", "instance",
             "feature", "distortion")


def total_steps(config, stage: int) -> int:
    """config.train.steps when >= 0, else stage1_steps / stage2_steps."""
    t = config.train
    if int(t.steps) >= 0:
        return int(t.steps)
    return int(t.stage1_steps if stage == 1 else t.stage2_steps)


@dataclasses.dataclass(frozen=True)
class StepSpec:
    """What the step depends on, hashable (a cache key for the compiled step)."""

    field: FieldSpec
    stage: int
    batch_rays: int
    eikonal_samples: int
    sdf_tau_m: float
    sdf_beta: float
    weights: tuple[tuple[str, float], ...]
    train_json: str  # the whole train group, so the optimiser matches the config exactly
    total_steps: int
    devices: int = 1  # config.train.devices resolved: > 1 shards the rays (train/parallel.py)
    instance_loss: str = "global"  # global | linear_assignment | contrastive (module docstring)
    contrastive_temperature: float = 0.1
    frozen: bool = False  # stage 2 trains the label branches only (train.stage2_frozen)
    depth_rays: int = 0  # rays per batch drawn from the pixels with depth (batcher.depth_rays)

    @classmethod
    def from_config(cls, config, stage: int) -> "StepSpec":
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage!r}")
        t = config.train
        missing = [k for k in LOSS_KEYS if k not in t.weights]
        if missing:
            raise ValueError(f"config.train.weights lacks {missing}")
        weights = {k: float(v) for k, v in t.weights.items()}
        if not bool(config.field.feature_propagation):  # the ablation: no distillation
            weights["feature"] = 0.0
        method = str(config.association.method)
        return cls(field=FieldSpec.from_config(config.field), stage=stage,
                   batch_rays=int(t.batch_rays), eikonal_samples=int(t.eikonal_samples),
                   sdf_tau_m=float(config.field.sdf_tau_m), sdf_beta=float(config.field.sdf_beta),
                   weights=tuple(sorted(weights.items())),
                   train_json=json.dumps({k: v for k, v in t.to_dict().items()
                                          if k not in LOOP_ONLY_KEYS}, sort_keys=True, default=str),
                   total_steps=total_steps(config, stage),
                   devices=parallel.num_devices(config),
                   instance_loss=method if method in PER_FRAME_METHODS else "global",
                   contrastive_temperature=float(config.association.contrastive_temperature),
                   frozen=stage == 2 and bool(t.stage2_frozen),
                   depth_rays=depth_rays(config))


def instance_targets(semantic: jax.Array, instance: jax.Array,
                     is_thing: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(slot int32 [R], mask bool [R]) of the instance loss from per-ray labels.

    semantic, instance int [R] (0 = unknown / none); is_thing bool [C + 1]. Stuff of a known
    class targets slot 0 ("none"); a thing pixel targets its global id; pixels of unknown
    class, and thing pixels whose mask was dropped (instance 0), carry no instance loss.
    """
    known = semantic > 0
    thing = is_thing[semantic]
    return jnp.where(thing, instance, 0), known & (~thing | (instance > 0))


FRAME_KEY = 65536  # mask key = frame * FRAME_KEY + per-frame id (uint16 ids; int32 keys)


def per_frame_mask_keys(semantic: jax.Array, instance: jax.Array, frame: jax.Array,
                        is_thing: jax.Array) -> jax.Array:
    """int32 [R]: a key unique to the ray's (frame, per-frame thing mask), -1 off thing masks."""
    on = is_thing[semantic] & (instance > 0)
    return jnp.where(on, frame * FRAME_KEY + instance, -1).astype(jnp.int32)


def matched_instance_targets(probs: jax.Array, semantic: jax.Array, instance: jax.Array,
                             frame: jax.Array, is_thing: jax.Array
                             ) -> tuple[jax.Array, jax.Array]:
    """(slot int32 [R], mask bool [R]) of Panoptic Lifting's instance loss on per-frame ids.

    probs float32 [R, I] composited slot probabilities (the matching sees them detached);
    semantic, instance (per-frame ids), frame int [R]. Each mask's cost for slot i is -mean
    p_i over its rays; masks are matched one-to-one per frame (hungarian_slots, on the host).
    Stuff rays target slot 0 like instance_targets; thing rays their mask's slot.
    """
    r = probs.shape[0]
    key = per_frame_mask_keys(semantic, instance, frame, is_thing)
    uniq, inv = jnp.unique(key, size=r, fill_value=-1, return_inverse=True)
    inv = inv.reshape(-1)
    p = jax.lax.stop_gradient(probs)
    sums = jax.ops.segment_sum(p, inv, num_segments=r)
    counts = jax.ops.segment_sum(jnp.ones((r,), p.dtype), inv, num_segments=r)
    cost = -sums / jnp.maximum(counts, 1.0)[:, None]
    slots = jax.pure_callback(
        lambda c, f, v: hungarian_slots(c, f, v).astype(np.int32),
        jax.ShapeDtypeStruct((r,), jnp.int32), cost, uniq // FRAME_KEY, uniq >= 0)
    ray_slot = slots[inv]
    on = key >= 0
    thing = is_thing[semantic]
    known = semantic > 0
    return (jnp.where(on, ray_slot, 0),
            known & (~thing | (on & (ray_slot > 0))))


def _instance_term(out: dict, tgt: dict, data: DeviceData, spec: StepSpec) -> jax.Array:
    """The instance loss of spec.instance_loss (module docstring)."""
    sem = tgt["semantic"]
    if spec.instance_loss == "linear_assignment":
        inst, inst_mask = matched_instance_targets(out["instance"], sem, tgt["instance"],
                                                   tgt["frame"], data.is_thing)
    elif spec.instance_loss == "contrastive":
        key = per_frame_mask_keys(sem, tgt["instance"], tgt["frame"], data.is_thing)
        return losses.contrastive_mask_loss(embedding=out["instance_feature"], mask_id=key,
                                            frame=tgt["frame"], mask=key >= 0,
                                            temperature=spec.contrastive_temperature)
    else:
        inst, inst_mask = instance_targets(sem, tgt["instance"], data.is_thing)
    return losses.cross_entropy(probs=out["instance"], labels=inst, mask=inst_mask)


def step_keys(base_key: jax.Array, step) -> jax.Array:
    """The keys [3] (batch, render, eikonal) of the step that starts at state.step = step."""
    return jax.random.split(jax.random.fold_in(base_key, step), 3)


def host_batch_key(base_key: jax.Array, step: int) -> jax.Array:
    """The batch key step `step` draws with: for batches gathered on the host
    (batcher.sample_batch_host), so they are the rays the in-step sampler would draw."""
    return _batch_key_jit(base_key, step)


@jax.jit
def _batch_key_jit(base_key, step):
    return step_keys(base_key, step)[0]


def _loss_terms(params: dict, data: DeviceData, keys: jax.Array, spec: StepSpec,
                batch: tuple | None = None) -> dict:
    k_batch, k_render, k_eik = keys  # step_keys
    # batch: (rays, targets) gathered on the host for k_batch, or drawn here from data's frames
    rays, tgt = (sample_batch(data, k_batch, spec.batch_rays, spec.depth_rays)
                 if batch is None else batch)
    rays, tgt = parallel.shard_rays((rays, tgt), parallel.ray_mesh(spec.devices))
    if spec.frozen:  # stage 1's geometry and colour fixed: their losses are constants
        out = render_label_rays(params, rays, k_render, spec.field, train=True)
        return _label_terms(out, tgt, data, spec)
    labels = spec.stage == 2
    out = render_rays(params, rays, k_render, spec.field, labels=labels, train=True)
    ones = jnp.ones_like(rays.depth)
    valid = rays.depth > 0
    terms = {"depth": losses.depth_l1(pred=out["depth"], target=rays.depth, mask=valid),
             "color": losses.color_l2(pred=out["rgb"], target=tgt["rgb"], mask=ones)}
    b = (rays.depth[:, None] - out["t"]) * metres_per_t(rays)[:, None]  # metres along the ray
    sample_mask = valid[:, None] & (b >= -spec.sdf_tau_m)
    terms["sdf_near"], terms["sdf_far"] = losses.sdf_loss(
        sdf=out["sdf"] * rays.scale, b=b, mask=sample_mask, tau=spec.sdf_tau_m,
        beta=spec.sdf_beta)
    eik = losses.eikonal(grad=out["grad"], mask=jnp.ones(out["grad"].shape[:-1]))
    if spec.eikonal_samples:
        x = jax.random.uniform(k_eik, (spec.eikonal_samples, 3), jnp.float32, -1.0, 1.0)
        _, g = sdf_and_grad(params, x, spec.field)
        eik = 0.5 * (eik + losses.eikonal(grad=g, mask=jnp.ones_like(x[:, 0])))
    terms["eikonal"] = eik
    if dict(spec.weights)["distortion"] > 0:  # off (0): the paper's losses, and no cost
        metres = metres_per_t(rays)[:, None]
        width = jnp.diff(out["t"], axis=-1, append=out["t"][:, -1:])
        terms["distortion"] = losses.distortion(
            weights=out["weights"], mid=interval_midpoints(out["t"]) * metres,
            width=width * metres, mask=ones)
    if labels:
        terms.update(_label_terms(out, tgt, data, spec))
    return terms


def _label_terms(out: dict, tgt: dict, data: DeviceData, spec: StepSpec) -> dict:
    """Stage 2's semantic, instance and (with features) feature losses of rendered rays."""
    sem = tgt["semantic"]
    terms = {"semantic": losses.cross_entropy(probs=out["semantic"], labels=sem, mask=sem > 0,
                                              class_weight=data.class_weight),
             "instance": _instance_term(out, tgt, data, spec)}
    if "feature" in tgt:
        terms["feature"] = losses.feature_l2(pred=out["feature"], target=tgt["feature"],
                                             mask=jnp.ones_like(sem, jnp.float32))
    return terms


@functools.lru_cache(maxsize=8)
def _optimizer(spec: StepSpec):
    train = ml_collections.ConfigDict(json.loads(spec.train_json))
    geometry_scale = 1.0
    if spec.stage == 2 and str(train.stage2_init) == "stage1":
        geometry_scale = float(train.stage2_geometry_lr_scale)
    return make_optimizer(train, spec.total_steps, geometry_scale=geometry_scale,
                          frozen=spec.frozen)


def optimizer_for(config, *, stage: int):
    """The optimiser the stage's step uses (same object: state and step always agree)."""
    return _optimizer(StepSpec.from_config(config, stage))


@functools.lru_cache(maxsize=8)
def _build(spec: StepSpec):
    optimizer = _optimizer(spec)
    weights = dict(spec.weights)

    def step(state: TrainState, data: DeviceData, batch: tuple | None = None):
        TRACES[spec.stage] += 1  # runs only while tracing
        keys = step_keys(state.key, state.step)

        def loss_fn(params):
            terms = _loss_terms(params, data, keys, spec, batch)
            total = sum(weights[k] * v for k, v in terms.items())
            return total, terms

        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = jax.tree.map(jnp.add, state.params, updates)
        metrics = {"loss": loss, **terms, "inv_s": inv_s(params["xi"]["s0"])}
        return TrainState(params, opt_state, state.step + 1, state.key), metrics

    return jax.jit(step, donate_argnums=(0,))


def make_train_step(config, *, stage: int):
    """The jitted step(state, data: DeviceData[, batch]) -> (state, metrics) for `stage`.

    batch: (rays, targets) of batcher.sample_batch_host for host_batch_key(state.key,
    state.step), for frames kept on the host; data then needs only center, scale and
    is_thing (DeviceData.without_frames). Without it the step draws its rays from data.

    The state argument is DONATED (do not reuse it after the call). metrics: dict of float32
    [] device arrays (loss, each weighted term's raw value, inv_s). Built once per distinct
    (field, train) config and cached, so repeated calls share one compilation.
    """
    return _build(StepSpec.from_config(config, stage))
