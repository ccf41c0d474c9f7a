"""Multi-host training: jax.distributed from the cluster's environment, frames split over hosts.

With `config.train.distributed` every process runs the one training program of train/step.py
over a one-axis Mesh of all processes' devices (train/parallel.py). The train state is
replicated; the per-frame pixel arrays (rgb, depth, labels, features) are padded to a
multiple of the devices and sharded along frames, each process reading and placing only its
own share (`jax.make_array_from_process_local_data`; the frame stacks stay lazy until then,
and what the checks and the draws need from all frames is summed over the processes:
`frame_summary`). The step draws the batch with the key a single
device would use and splits it along the rays, so each device renders and differentiates its
share of the rays; fetching a ray's pixels from the frame shards moves only ray indices and
the gathered values (local gathers and an all-reduce), never the frames. Hence the losses are
one process's over the same global batch, up to float reduction order. Only process 0 writes
(metrics, checkpoints: train/loop.py); the others wait for it at barriers.

Train one stage of a run on every process (README, "Several devices"):

  python -m panrecon_jax.train.distributed --stage 1 --config configs/smoke.py \
      --workdir /shared/runs/smoke --config.train.distributed=True
"""

from __future__ import annotations

import contextlib

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from panrecon_jax.data.scene import (SceneNorm, box_frames, box_norm, depth_points,
                                     trimmed_bounds)
from panrecon_jax.errors import UserInputError
from panrecon_jax.train.batcher import FrameSummary

# DeviceData fields with a leading frame axis that are sharded (K / c2w stay whole: small)
FRAME_FIELDS = ("rgb", "depth", "semantic", "instance", "features")


def initialize(config) -> None:
    """Start jax.distributed once when config.train.distributed (before any JAX computation).

    Unset keys (coordinator_address "", num_processes 0, process_id -1) come from the cluster
    (SLURM, Open MPI) or JAX_COORDINATOR_ADDRESS, as jax.distributed.initialize finds them.
    On CPU the cross-process collectives are gloo unless another implementation was chosen.
    """
    t = config.train
    if not bool(t.distributed) or jax.distributed.is_initialized():
        return
    from jax._src import xla_bridge  # no public "has JAX started" query

    if xla_bridge.backends_are_initialized():
        raise UserInputError(
            "config.train.distributed=True: jax.distributed must start before any JAX "
            "computation, and JAX already ran in this process; train with `python -m "
            "panrecon_jax.train.distributed` or call panrecon_jax.train.distributed."
            "initialize(config) first")
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=str(t.coordinator_address) or None,
            num_processes=int(t.num_processes) or None,
            process_id=None if int(t.process_id) < 0 else int(t.process_id))
    except ValueError as e:  # nothing in the environment names the processes
        raise UserInputError(
            f"config.train.distributed=True but jax.distributed.initialize failed ({e}): "
            "run under SLURM / Open MPI, or set config.train.coordinator_address (host:port "
            "of process 0), config.train.num_processes and config.train.process_id") from None


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0; always true on one process)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process got here (nothing to wait for on one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


@contextlib.contextmanager
def primary_first(name: str):
    """Process 0 runs the block first (it may repair files); the others after it."""
    if not is_primary():
        barrier(name)
    yield
    if is_primary():
        barrier(name)


def replicate_global(tree, mesh: Mesh):
    """Every leaf (the same value on every process) as one array replicated over mesh."""
    sharding = NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def padded_frames(num_frames: int, mesh: Mesh) -> int:
    """num_frames rounded up to a multiple of the mesh's devices (equal blocks per device)."""
    return -(-num_frames // mesh.size) * mesh.size


def process_frames(num_frames: int, mesh: Mesh) -> slice:
    """The frames (of num_frames padded to a multiple of the mesh's devices) this process holds."""
    padded = padded_frames(num_frames, mesh)
    index = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0])).addressable_devices_indices_map(
        (padded,))
    starts = sorted(int(s[0].start or 0) for s in index.values())
    stops = sorted(int(padded if s[0].stop is None else s[0].stop) for s in index.values())
    if any(a != b for a, b in zip(starts[1:], stops[:-1])):
        raise RuntimeError(f"process {jax.process_index()}'s devices hold frames "
                           f"{list(zip(starts, stops))}, not one contiguous block")
    return slice(starts[0], stops[-1])


def shard_frames(host, mesh: Mesh):
    """DeviceData of numpy arrays (TrainData.host_arrays, all N frames) as global arrays.

    FRAME_FIELDS [N, ...] are zero-padded to a multiple of the devices and sharded along
    frames: this process transfers only its own block. The rest is replicated.
    """
    n = int(host.K.shape[0])
    share = process_frames(n, mesh)
    padded = padded_frames(n, mesh)
    frames = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))

    def place(name, x):
        if x is None:
            return None
        if name not in FRAME_FIELDS:
            return replicate_global(x, mesh)
        local = np.asarray(x[share.start:min(share.stop, n)])
        pad = share.stop - share.start - local.shape[0]  # the padding frames of the last block
        if pad:
            local = np.concatenate([local, np.zeros((pad,) + local.shape[1:], local.dtype)])
        return jax.make_array_from_process_local_data(frames, local, (padded,) + x.shape[1:])

    return type(host)(**{k: place(k, v) for k, v in host._asdict().items()})


def _gathered(x: np.ndarray) -> list[np.ndarray]:
    """Every process's int32 1-D array x (of any length), in process order."""
    from jax.experimental import multihost_utils

    x = np.asarray(x, np.int32)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([x.size], np.int32)))[:, 0]
    padded = np.zeros(int(sizes.max(initial=0)), np.int32)
    padded[:x.size] = x
    rows = np.asarray(multihost_utils.process_allgather(padded))
    return [row[:size] for row, size in zip(rows, sizes)]


def own_frames(num_frames: int, mesh: Mesh) -> slice:
    """process_frames without the padding frames: the frames of num_frames this process reads."""
    share = process_frames(num_frames, mesh)
    return slice(min(share.start, num_frames), min(share.stop, num_frames))


def _gathered_words(x: np.ndarray) -> list[np.ndarray]:
    """_gathered of a 1-D 8-byte array (int64, float64), bit for bit: sent as int32 words
    (JAX without x64 would wrap int64 and round float64)."""
    x = np.ascontiguousarray(x)
    return [p.view(x.dtype) for p in _gathered(x.view(np.int32))]


def _gathered_row_blocks(rows: np.ndarray) -> list[np.ndarray]:
    """Every process's float64 rows [M_p, k] (k the same everywhere), bit for bit, in
    process order."""
    rows = np.ascontiguousarray(rows, np.float64)
    return [p.reshape(-1, rows.shape[1]) for p in _gathered_words(rows.reshape(-1))]


def gathered_rows(rows: np.ndarray, num_frames: int, mesh: Mesh) -> np.ndarray:
    """float64 [M, k]: every process's rows (of its own_frames) in frame order, bit for bit."""
    return _in_frame_order(_gathered_row_blocks(rows), num_frames, mesh)


def _in_frame_order(parts: list[np.ndarray], num_frames: int, mesh: Mesh) -> np.ndarray:
    """The processes' gathered parts (process order) concatenated in their frame blocks' order."""
    starts = [int(a[0]) for a in _gathered(np.array([own_frames(num_frames, mesh).start]))]
    return np.concatenate([parts[i] for i in np.argsort(starts, kind="stable")])


def frame_summary(data, mesh: Mesh, **kw) -> FrameSummary:
    """data.summary(**kw) of all frames, each process reading only its own block (the frames
    shard_frames places on its devices): the id maxima's max, the counts' sum and the depth
    pixels of the blocks in frame order."""
    mine = data.summary(own_frames(data.num_frames, mesh), **kw)
    tops = _gathered(np.array([mine.top_class, mine.top_instance]))
    counts = None
    if mine.counts is not None:
        parts = _gathered_words(np.asarray(mine.counts, np.int64))
        counts = np.zeros(max(len(p) for p in parts), np.int64)
        for p in parts:
            counts[:len(p)] += p
    pixels = None
    if mine.depth_pixels is not None:
        pixels = _in_frame_order(_gathered(mine.depth_pixels), data.num_frames,
                                 mesh).astype(np.int32)
    return FrameSummary(max(int(t[0]) for t in tops), max(int(t[1]) for t in tops), counts,
                        pixels)


def tail_size(n: int, trim: float) -> int:
    """Points per axis at each end of n that hold the `trim` % percentiles: NumPy reads the
    two order statistics around (n - 1) trim / 100, plus one spare for its float rounding."""
    return min(int(np.ceil((n - 1) * trim / 100.0)) + 3, n)


def point_tails(pts: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(smallest, largest) float64 [min(m, M), 3]: each axis's m extreme values of pts [M, 3]."""
    pts = np.asarray(pts, np.float64)
    k = min(m, len(pts))
    if k == len(pts):
        return pts, pts
    return (np.partition(pts, k - 1, axis=0)[:k],
            np.partition(pts, len(pts) - k, axis=0)[len(pts) - k:])


def bounds_from_tails(lows: list[np.ndarray], highs: list[np.ndarray], n: int,
                      trim: float) -> tuple[np.ndarray, np.ndarray]:
    """trimmed_bounds(all points, trim), bit for bit, from each part's point_tails(part,
    tail_size(n, trim)); n: the points of all parts together.

    The percentiles read only order statistics within the m extreme values of each axis, so
    they are those of n values made of the global m smallest, the global m largest and the
    m-th smallest repeated between them (NumPy's own interpolation, so no formula of it is
    copied here). Needs 2 m <= n; smaller point sets are gathered whole (scene_norm).
    """
    m = tail_size(n, trim)
    if 2 * m > n:
        raise ValueError(f"bounds_from_tails needs 2 x {m} <= {n} points; gather them whole")
    low = np.sort(np.concatenate(lows), axis=0)[:m]
    high = np.sort(np.concatenate(highs), axis=0)[-m:]
    return trimmed_bounds(np.concatenate([low, np.broadcast_to(low[-1], (n - 2 * m, 3)), high]),
                          trim)


def scene_norm(depth, K: np.ndarray, c2w: np.ndarray, mesh: Mesh | None, *, trim: float,
               margin: float = 0.1, stride: int = 4, max_frames: int = 200) -> SceneNorm:
    """Scene.normalization of these frames (depth [N, H, W] m, lazy or not), each process
    back-projecting only the box's frames within its own block (own_frames; mesh None: one
    device, every frame); the processes exchange each axis's extreme points, never the
    frames. Bit for bit one process's box."""
    own = slice(0, len(c2w)) if mesh is None else own_frames(len(c2w), mesh)
    frames = [i for i in box_frames(len(c2w), max_frames) if own.start <= i < own.stop]
    pts = depth_points(depth, K, c2w, frames, stride=stride)
    n = int(sum(int(c[0]) for c in _gathered(np.array([len(pts)]))))
    if n == 0:
        raise UserInputError("no valid depth in any training frame of any process; cannot "
                             "bound the scene")
    m = tail_size(n, trim)
    if 2 * m > n:  # a handful of points: the percentiles of all of them (in any order)
        lo, hi = trimmed_bounds(np.concatenate(_gathered_row_blocks(pts)), trim)
    else:
        low, high = point_tails(pts, m)
        lo, hi = bounds_from_tails(_gathered_row_blocks(low), _gathered_row_blocks(high), n, trim)
    return box_norm(lo, hi, c2w, margin=margin)


def _norm_values(norm: SceneNorm | None) -> np.ndarray:
    """float64 [10]: center, scale, bounds (NaN for no box), to compare processes' boxes."""
    if norm is None:
        return np.full(10, np.nan)
    return np.concatenate([norm.center, [norm.scale], norm.bounds_min, norm.bounds_max])


def run_norm(r, mesh: Mesh | None) -> SceneNorm:
    """r.norm (the stored scene box, or a new one process 0 writes), each process reading
    only its own frames' depth when none is stored (scene_norm); the same on every process."""
    stored = r.stored_norm()
    boxes = _gathered_words(_norm_values(stored))
    if all(np.isnan(b).all() for b in boxes):  # no process found one: make it together
        train = r.scene.select(r.split[0])
        norm = scene_norm(train.depth, train.K, train.c2w, mesh,
                          trim=float(r.config.data.box_trim_percent))
        if is_primary():
            r.store_norm(norm)
        barrier("scene norm written")
    elif any(b.tobytes() != boxes[0].tobytes() for b in boxes):
        raise UserInputError(
            f"{r.path('scene_norm.json')} is not the same file for every process (or missing "
            "for some): the workdir must be one folder shared by all hosts")
    else:
        norm = stored
    r.norm = norm
    return norm


def train_stage(config, stage: int) -> None:
    """Train `stage` (1 or 2) of config's run on every process; process 0 holds the workdir.

    Stage 1 trains the field only (the pipeline meshes it when it continues the run); stage 2
    is the pipeline's stage function (it only trains), so the association must be done.
    """
    if stage not in (1, 2):
        raise UserInputError(f"--stage must be 1 or 2, got {stage}")
    initialize(config)
    from panrecon_jax import pipeline, stages
    from panrecon_jax.train import loop, parallel
    from panrecon_jax.train.batcher import TrainData
    from panrecon_jax.workdir_lock import WorkdirLock

    r = pipeline.checked_run(config, log=print if is_primary() else (lambda line: None))
    with WorkdirLock(r.dir) if is_primary() else contextlib.nullcontext():
        norm = run_norm(r, parallel.ray_mesh(parallel.num_devices(r.config)))
        if stage == 1:
            data = TrainData.from_scene(r.scene.select(r.split[0]), lazy=True)  # own frames
            loop.train(r.config, 1, data, norm, r.path("stage1"), progress=is_primary())
        else:
            stages.run_stage2(r)
        barrier("train_stage done")  # process 0 keeps the lock until everyone finished


def _main() -> None:
    from absl import app, flags
    from ml_collections import config_flags

    config_flag = config_flags.DEFINE_config_file("config", None, "Experiment config file.",
                                                  lock_config=True)
    workdir = flags.DEFINE_string("workdir", "", "Run folder (default runs/<config name>).")
    stage = flags.DEFINE_integer("stage", 1, "The training stage to run: 1 or 2.")
    flags.mark_flag_as_required("config")

    def main(argv):
        del argv
        config = config_flag.value
        if workdir.value:
            config.workdir = workdir.value
        train_stage(config, stage.value)

    app.run(main)


if __name__ == "__main__":
    _main()
