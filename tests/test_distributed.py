"""Multi-host training (train.distributed): two processes on localhost give one process's losses.

Two worker processes (one CPU device each, gloo collectives) train stage 2 of a tiny field
(geometry, colour, labels, features: every per-frame array is sharded) together, each holding
its block of the frames; one plain process trains the same config (the same global batch
every step). The labels are random: this checks the arithmetic, not the method.
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
STEPS = 4  # losses logged every 2 steps
NUM_FRAMES = 15  # odd: the last process's frame block is padded

# One training process: argv = process_id (-1 = plain, not distributed), port, workdir.
SCRIPT = r"""
import json, sys, time
t_start = time.time()
process_id, port, workdir = int(sys.argv[1]), sys.argv[2], sys.argv[3]
overrides = {"train.log_every": 2, "train.ckpt_every": 1000, "train.ckpt_every_s": 0.0,
             "train.stage2_frozen": False,  # a fresh field: every branch trains
             # half the rays from the pixels with depth, class-balanced, a fresh field on the
             # estimated ground plane: the depth-pixel index, the label counts and the plane's
             # points come from each process's own frames, combined
             "train.depth_ray_share": 0.5, "train.semantic_class_balance": 0.25,
             "field.sdf_init": "ground_plane"}
if process_id >= 0:
    overrides.update({"train.distributed": True, "train.devices": 0, "train.num_processes": 2,
                      "train.process_id": process_id,
                      "train.coordinator_address": f"127.0.0.1:{port}"})
from panrecon_jax.config import load_config, class_registry
config = load_config("configs/smoke.py", overrides)
from panrecon_jax.train import distributed
distributed.initialize(config)  # before the scene is loaded: that may run JAX
import jax
import numpy as np
from panrecon_jax.data.load import load_scene
from panrecon_jax.train import loop
from panrecon_jax.train.batcher import TrainData

scene = load_scene(config)
print(f"scene at {time.time() - t_start:.1f} s", file=sys.stderr)
norm = scene.normalization()
data = TrainData.from_scene(scene, np.arange(NUM_FRAMES))
rng = np.random.default_rng(0)  # random labels: the same in every process
shape = data.depth.shape
data = data.with_labels(rng.integers(0, class_registry(config).num_classes + 1, shape),
                        rng.integers(0, 4, shape),
                        rng.normal(size=shape[:1] + (6, 8, int(config.field.feature_dim))))
KINDS = ("rgb", "depth", "semantic", "instance")
reads = {kind: set() for kind in KINDS}  # the frames each process reads, as a loader's would
if process_id >= 0:
    from panrecon_jax.data.scene import LazyFrames

    def recorded(kind, stack):
        def read(i):
            reads[kind].add(i)
            return stack[i]
        return LazyFrames(range(NUM_FRAMES), read, stack.shape[1:], stack.dtype)

    data = TrainData(**{k: recorded(k, getattr(data, k)) for k in KINDS}, K=data.K,
                     c2w=data.c2w, names=data.names, features=data.features)
out = {"process": jax.process_index(), "processes": jax.process_count(),
       "devices": jax.device_count()}
for stage in (2,):  # a fresh labelled field
    t0 = time.time()
    params = loop.train(config, stage, data, norm, f"{workdir}/stage{stage}", until_step=STEPS,
                        progress=False)
    if distributed.is_primary():
        out[f"losses{stage}"] = [json.loads(l)["loss"]
                                 for l in open(f"{workdir}/stage{stage}/metrics.jsonl")]
    print(f"stage {stage}: {time.time() - t0:.1f} s", file=sys.stderr)
    out[f"params{stage}"] = [float(np.asarray(x, np.float64).sum())
                             for x in jax.tree.leaves(params)]
out["frames_read"] = {kind: sorted(read) for kind, read in reads.items()}  # in training
kw = dict(num_classes=len(class_registry(config).thing_mask()), counts=True, depth_pixels=True)
mesh = loop.parallel.ray_mesh(loop.parallel.num_devices(config))
summary = distributed.frame_summary(data, mesh, **kw) if process_id >= 0 else \
    data.summary(**kw)
out["summary"] = [summary.top_class, summary.top_instance, summary.counts.tolist(),
                  len(summary.depth_pixels), summary.depth_pixels.tobytes().hex()[:4096],
                  int(summary.depth_pixels.astype(np.int64).sum())]
host = data.host_arrays(norm, thing_mask=class_registry(config).thing_mask())
mesh = loop.parallel.ray_mesh(loop.parallel.num_devices(config))
placed = loop.parallel.place(config, None, host, mesh)[1]
out["frames_held"] = [int(s.data.shape[0]) for s in placed.rgb.addressable_shards]
# the scene box of the training frames: each process back-projects only its own frames' depth
sub = scene.select(np.arange(NUM_FRAMES))
box_reads = set()
if process_id >= 0:
    def read_depth(i):
        box_reads.add(i)
        return sub.depth[i]
    box = distributed.scene_norm(LazyFrames(range(NUM_FRAMES), read_depth, sub.depth.shape[1:],
                                            sub.depth.dtype), sub.K, sub.c2w, mesh, trim=0.05)
else:
    box = sub.normalization(trim=0.05)
out["box"] = [float(v).hex() for v in distributed._norm_values(box)]
out["box_frames_read"] = sorted(box_reads)
print("@@" + json.dumps(out), flush=True)
""".replace("NUM_FRAMES", str(NUM_FRAMES)).replace("STEPS", str(STEPS))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(process_id: int, port: int, workdir: Path) -> subprocess.Popen:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")  # one CPU device per process
    return subprocess.Popen([sys.executable, "-c", SCRIPT, str(process_id), str(port),
                             str(workdir)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen) -> dict:
    try:
        stdout, stderr = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads(next(l for l in stdout.splitlines() if l.startswith("@@"))[2:])


@pytest.mark.slow
def test_two_processes_on_localhost_give_the_losses_of_one(tmp_path):
    from jax._src.lib import _jax  # the compiled extension: gloo is built in or not

    if not hasattr(_jax, "make_gloo_tcp_collectives"):
        pytest.skip("this jaxlib has no gloo CPU collectives (jax_cpu_collectives_implementation)")
    port = _free_port()
    # each process its own workdir: process 1 must write nothing at all
    workers = [_start(i, port, tmp_path / f"p{i}") for i in (0, 1)]
    one = _result(_start(-1, port, tmp_path / "one"))
    p0, p1 = (_result(w) for w in workers)
    assert (p0["process"], p1["process"]) == (0, 1)
    assert p0["processes"] == p1["processes"] == 2 and p0["devices"] == 2
    assert one["processes"] == 1 and one["devices"] == 1
    # every process holds only its own block of frames: 15 frames padded to 2 x 8
    assert p0["frames_held"] == p1["frames_held"] == [8]
    # what the checks and the draws need from all frames, summed over the processes' own
    assert p0["summary"] == p1["summary"] == one["summary"]
    # and reads only those from its (lazy) stacks, the label checks and counts included
    for kind in ("rgb", "depth", "semantic", "instance"):
        assert p0["frames_read"][kind] == list(range(8)), kind
        assert p1["frames_read"][kind] == list(range(8, NUM_FRAMES)), kind
    # the scene box from each process's own frames' depth: one process's box, bit for bit
    assert p0["box"] == p1["box"] == one["box"]
    assert p0["box_frames_read"] == list(range(8))
    assert p1["box_frames_read"] == list(range(8, NUM_FRAMES))
    for stage in (2,):
        assert len(one[f"losses{stage}"]) == len(p0[f"losses{stage}"]) == STEPS // 2
        np.testing.assert_allclose(p0[f"losses{stage}"], one[f"losses{stage}"],
                                   rtol=1e-4, atol=1e-6)
        # both processes end with the same (replicated) params, those of one process
        np.testing.assert_allclose(p1[f"params{stage}"], p0[f"params{stage}"], rtol=0, atol=0)
        np.testing.assert_allclose(p0[f"params{stage}"], one[f"params{stage}"],
                                   rtol=1e-3, atol=1e-3)
        assert (tmp_path / "p0" / f"stage{stage}" / "ckpt" / "meta.json").is_file()
    assert not [p for p in (tmp_path / "p1").rglob("*") if p.is_file()]


def test_gathered_words_keep_int64_and_float64_bit_for_bit():
    """One process: the gather of 8-byte values through JAX's int32 (no x64) is exact."""
    from panrecon_jax.train import distributed

    counts = np.array([3_000_000_000, 5, 2**40 + 1], np.int64)  # past int32
    (back,) = distributed._gathered_words(counts)
    assert back.dtype == np.int64 and back.tolist() == counts.tolist()
    rows = np.array([[0.1, -2.5e-17, 1e300]])
    (flat,) = distributed._gathered_words(rows.reshape(-1))
    assert flat.tobytes() == rows.tobytes()


def test_distributed_refuses_a_late_start_and_a_part_of_the_devices():
    import jax

    from panrecon_jax.config import load_config
    from panrecon_jax.errors import UserInputError
    from panrecon_jax.train import distributed, parallel

    jax.devices()  # JAX has started in this process: too late to join a cluster
    config = load_config("configs/smoke.py", {"train.distributed": True, "train.devices": 1})
    with pytest.raises(UserInputError, match="before any JAX computation"):
        distributed.initialize(config)
    have = len(jax.devices())
    config = load_config("configs/smoke.py", {"train.distributed": True,
                                              "train.devices": have + 1})
    with pytest.raises(ValueError, match="spans all"):
        parallel.num_devices(config)
    config = load_config("configs/smoke.py", {"train.distributed": False})
    distributed.initialize(config)  # off: nothing happens, this process is the only one
    assert distributed.is_primary()


@pytest.mark.parametrize("trim", [0.0, 0.05, 2.5, 49.0])
def test_bounds_from_tails_are_numpys_percentiles_bit_for_bit(trim):
    from panrecon_jax.train.distributed import bounds_from_tails, point_tails, tail_size

    rng = np.random.default_rng(int(trim * 100))
    for sizes in ([5000, 3000, 1], [0, 4000], [2500, 2500, 2500], [7, 0, 5]):
        # ties (rounded values) and outliers, so the order statistics are not all distinct
        parts = [np.round(rng.standard_cauchy((k, 3)) * 4.0, 1) for k in sizes]
        parts = [p + 0.0 for p in parts]  # as depth_points gives them: no -0.0
        every = np.concatenate(parts)
        n = len(every)
        m = tail_size(n, trim)
        if 2 * m > n:  # scene_norm gathers such sets whole (the test below)
            continue
        lows, highs = zip(*(point_tails(part, m) for part in parts))
        lo, hi = bounds_from_tails(list(lows), list(highs), n, trim)
        assert lo.tobytes() == np.percentile(every, trim, axis=0).tobytes(), sizes
        assert hi.tobytes() == np.percentile(every, 100 - trim, axis=0).tobytes(), sizes
        # each part sends at most m rows per end, whatever its size
        assert all(len(a) <= m for a in lows + highs)


def test_bounds_from_tails_refuses_a_point_set_its_tails_cover():
    from panrecon_jax.train.distributed import bounds_from_tails, point_tails, tail_size

    pts = np.arange(12.0).reshape(4, 3)
    m = tail_size(4, 0.05)
    low, high = point_tails(pts, m)
    with pytest.raises(ValueError, match="gather them whole"):
        bounds_from_tails([low], [high], 4, 0.05)


@pytest.mark.parametrize("valid", [None, 3])
def test_scene_norm_of_one_process_is_the_scenes_box_bit_for_bit(valid):
    """scene_norm on one process (the whole block its own): Scene.normalization's box, also
    when a handful of depth pixels is all there is (the points gathered whole)."""
    from panrecon_jax.data.scene import Scene
    from panrecon_jax.train import distributed, parallel

    rng = np.random.default_rng(1)
    n, h, w = 6, 24, 32
    depth = rng.uniform(0.5, 4.0, (n, h, w)).astype(np.float32)
    if valid is not None:  # only `valid` pixels on the stride-4 lattice have depth
        keep = np.zeros_like(depth, bool)
        keep[:valid, 0, 0] = True
        depth = np.where(keep, depth, 0.0).astype(np.float32)
    K = np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])
    c2w = np.repeat(np.eye(4)[None], n, axis=0)
    c2w[:, :3, 3] = rng.normal(size=(n, 3))
    import contextlib

    empty = pytest.warns(UserWarning, match="no valid depth") if valid else contextlib.nullcontext()
    with empty:  # the frames past `valid` have no depth at all
        scene = Scene(rgb=np.zeros((n, h, w, 3), np.uint8), depth=depth,
                      K=np.repeat(K[None], n, 0), c2w=c2w, names=[f"f{i}" for i in range(n)])
    import jax
    from jax.sharding import Mesh

    for mesh in (parallel.ray_mesh(1), Mesh(np.asarray(jax.devices()[:1]), (parallel.AXIS,))):
        for trim in (0.0, 0.05, 10.0):
            got = distributed.scene_norm(scene.depth, scene.K, scene.c2w, mesh, trim=trim)
            want = scene.normalization(trim=trim)
            assert (distributed._norm_values(got).tobytes()
                    == distributed._norm_values(want).tobytes()), (mesh, trim)
