"""The train state pytree and the optimiser with per-group learning rates.

Groups (by the top-level key of the field params, see field/model.py): 'grid' (hash tables,
lr_grid), 'xi' (NeuS temperature, lr_xi), everything else = decoders (lr_decoder). The
geometry table and the SDF head form their own groups at geometry_lr_scale times those
rates (and stage 2 from stage 1 at train.stage2_geometry_lr_scale times that): an Adam
step moves the normalised SDF by about lr, which is lr * SceneNorm.scale in metres, 3 cm in
a room but 90 cm on a 160 m street. Each rate decays exponentially to lr_decay_final of
itself at the last step. Adam with b2 = 0.99 and
eps = 1e-15 (Instant-NGP's settings for hash tables, whose rows get sparse gradients).
With train.stage2_frozen, stage 2's geometry, colour and temperature are one "frozen" group
that optax.set_to_zero leaves unchanged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

GROUPS = ("grid", "decoder", "xi", "geometry_grid", "geometry_decoder", "frozen")
# what stage 2 keeps fixed with train.stage2_frozen: stage 1's geometry, colour and temperature
FROZEN_TOP = ("sdf", "color", "xi", "sky")
FROZEN_GRIDS = ("geometry", "color")


class TrainState(NamedTuple):
    """Everything a step changes; a checkpoint is exactly this pytree."""

    params: dict
    opt_state: optax.OptState
    step: jax.Array  # int32 [], steps done
    key: jax.Array  # uint32 [2], the run's base key (the step folds its index in)


def param_groups(params: dict, *, frozen: bool = False) -> dict:
    """The group name of every leaf, as a pytree of strings shaped like params; frozen: the
    stage-1 branches (FROZEN_TOP, FROZEN_GRIDS) form the group "frozen"."""
    def group(top: str, path) -> str:
        if frozen and (top in FROZEN_TOP or (top == "grid" and path[0].key in FROZEN_GRIDS)):
            return "frozen"
        if top == "xi":
            return "xi"
        if top == "grid":
            return "geometry_grid" if path[0].key == "geometry" else "grid"
        return "geometry_decoder" if top == "sdf" else "decoder"

    return {k: jax.tree_util.tree_map_with_path(lambda p, _, k=k: group(k, p), v)
            for k, v in params.items()}


def make_optimizer(train_cfg, total_steps: int, *, geometry_scale: float = 1.0,
                   frozen: bool = False) -> optax.GradientTransformation:
    """Adam per group with exponential decay to lr_decay_final at `total_steps`.

    geometry_scale: a further factor on the geometry groups (stage 2 from stage 1's geometry).
    frozen: the stage-1 branches get no update and no Adam state (train.stage2_frozen).
    """
    final = float(train_cfg.lr_decay_final)
    if not 0 < final <= 1:
        raise ValueError(f"config.train.lr_decay_final must be in (0, 1], got {final}")
    steps = max(int(total_steps), 1)
    geo = float(train_cfg.geometry_lr_scale)
    if not geo > 0:
        raise ValueError(f"config.train.geometry_lr_scale must be > 0, got {geo}")
    if not geometry_scale > 0:
        raise ValueError(f"config.train.stage2_geometry_lr_scale must be > 0, got {geometry_scale}")
    geo *= float(geometry_scale)
    rates = {"grid": float(train_cfg.lr_grid), "decoder": float(train_cfg.lr_decoder),
             "xi": float(train_cfg.lr_xi), "geometry_grid": geo * float(train_cfg.lr_grid),
             "geometry_decoder": geo * float(train_cfg.lr_decoder)}
    tx = {g: optax.adam(optax.exponential_decay(lr, transition_steps=steps, decay_rate=final),
                        b1=0.9, b2=0.99, eps=1e-15)
          for g, lr in rates.items()}
    if frozen:  # only then: the optimiser state of the other stages keeps its layout
        tx["frozen"] = optax.set_to_zero()
    return optax.multi_transform(tx, lambda params: param_groups(params, frozen=frozen))


def init_state(params: dict, optimizer: optax.GradientTransformation, seed: int) -> TrainState:
    """Step 0 state for params (copied, so the caller's arrays survive donation)."""
    params = jax.tree.map(jnp.array, params)
    return TrainState(params, optimizer.init(params), jnp.asarray(0, jnp.int32),
                      jax.random.PRNGKey(int(seed)))
