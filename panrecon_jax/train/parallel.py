"""Data-parallel training over local devices: rays sharded, parameters and frames replicated.

`config.train.devices` picks the devices (1 = one device, the default; 0 = all of
`jax.devices()`; n = the first n). With more than one, the train state and the training
frames are replicated over a one-axis `Mesh` ("rays"), and inside the jitted step the
sampled batch of rays is constrained to be split along that axis, so every device renders
and differentiates its share of the rays and XLA all-reduces the gradients. The program is
the single-device one (same key, same rays), so the losses agree with one device up to
float reduction order. With config.train.distributed the mesh spans every process's devices
and the frames are sharded over them instead (train/distributed.py; README, "Several devices").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "rays"


def num_devices(config) -> int:
    """How many devices config.train.devices asks for (checked against what exists)."""
    want = int(config.train.devices)
    have = len(jax.devices())
    if want < 0:
        raise ValueError(f"config.train.devices must be >= 0 (0 = all), got {want}")
    n = have if want == 0 else want
    if bool(config.train.distributed) and n != have:
        raise ValueError(f"config.train.devices={want} with config.train.distributed: the mesh "
                         f"spans all {have} devices of the {jax.process_count()} processes "
                         "(set 0 = all)")
    if n > have:
        raise ValueError(f"config.train.devices={want} but only {have} devices exist "
                         f"({jax.devices()[0].platform}); on CPU, set XLA_FLAGS="
                         "--xla_force_host_platform_device_count=N before starting Python")
    batch = int(config.train.batch_rays)
    if batch % n:
        raise ValueError(f"config.train.batch_rays={batch} must be a multiple of the "
                         f"{n} devices of config.train.devices")
    return n


@functools.lru_cache(maxsize=8)
def ray_mesh(n: int) -> Mesh | None:
    """A one-axis mesh over the first n devices, or None for a single device."""
    if n <= 1:
        return None
    return Mesh(np.asarray(jax.devices()[:n]), (AXIS,))


def replicate(tree, mesh: Mesh | None):
    """Place every leaf of tree on all devices of mesh (unchanged for a single device)."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def shard_rays(tree, mesh: Mesh | None):
    """Constrain (inside jit) every leaf with a leading ray axis [R, ...] to split along it.

    Scalars (e.g. Rays.scale) stay replicated.
    """
    if mesh is None:
        return tree

    def spec(x):
        return NamedSharding(mesh, PartitionSpec(AXIS) if np.ndim(x) else PartitionSpec())

    return jax.lax.with_sharding_constraint(tree, jax.tree.map(spec, tree))


def frames_split(config, mesh: Mesh | None) -> bool:
    """Whether the frames are split over processes: config.train.distributed over a mesh
    (each process then reads and places only its own block, train/distributed.py)."""
    return mesh is not None and bool(config.train.distributed)


def place(config, state, host_data, mesh: Mesh | None):
    """(state, DeviceData) where the step wants them; host_data: TrainData.host_arrays.

    One process: both on the default device, or replicated over mesh. Distributed
    (config.train.distributed, several devices): the state replicated over every process's
    devices, the frames sharded along their frame axis (distributed.shard_frames).
    """
    if frames_split(config, mesh):
        from panrecon_jax.train import distributed

        return distributed.replicate_global(state, mesh), distributed.shard_frames(host_data, mesh)
    return replicate((state, jax.tree.map(jnp.asarray, host_data)), mesh)
