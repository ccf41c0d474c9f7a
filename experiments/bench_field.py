"""Speed of the stage-1 train step: the CPU default and a fixed reference configuration.

Run:  python experiments/bench_field.py   (prints JSON; experiments/benchmark.py merges it)

Keys: train_samples_per_s, train_rays_per_s, step_s (median wall), step_cpu_s (median
CPU-seconds of this process, steadier than wall time on a shared machine), compile_s (first call), matmul_gflops
(float32 2048^2 matmul rate measured in the same run), flops_ratio (achieved step FLOP/s /
matmul FLOP/s), peak_rss_mib, and the same step figures under "reference": geometry and
colour grids 16 levels x 2 features, T = 2^19, resolution 16 -> 2048; SDF MLP 1 x 128 with a
15-d feature output; colour MLP 3 x 64; 4096 rays x 64 samples (24 band, 24 uniform, 16
importance); depth, colour, SDF and eikonal losses. "reference_grad_samples" {K: the same}: the
reference with field.grad_samples = K (an option: the gradient and colour at the K heaviest).

"stage2" holds the default stage-2 step's median seconds with the geometry trained
(trained_step_s) and fixed (frozen_step_s, train.stage2_frozen), timed in turn.

Step FLOPs are counted from the MLP shapes only (hash-grid gathers are memory-bound and
not counted): per sample, the SDF MLP runs forward, its input-gradient pass (eikonal /
normals) and the backward of both (about 2x each), so 6x its forward FLOPs; the colour
MLP runs forward and backward, 3x. Forward FLOPs of a layer are 2 * in * out.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from panrecon_jax.config import load_config  # noqa: E402
from panrecon_jax.data import camera  # noqa: E402
from panrecon_jax.data.scene import SceneNorm  # noqa: E402
from panrecon_jax.field.heads import mlp_flops  # noqa: E402
from panrecon_jax.field.model import FieldSpec  # noqa: E402
from panrecon_jax.train import loop, step as step_mod  # noqa: E402
from panrecon_jax.train.batcher import TrainData  # noqa: E402
from panrecon_jax.train.state import init_state  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

REFERENCE = {
    "field.geometry.levels": 16, "field.geometry.features": 2, "field.geometry.log2_table": 19,
    "field.geometry.base_res": 16, "field.geometry.max_res": 2048,
    "field.color.levels": 16, "field.color.features": 2, "field.color.log2_table": 19,
    "field.color.base_res": 16, "field.color.max_res": 2048,
    "field.sdf_hidden": 128, "field.sdf_layers": 1, "field.geo_feature_dim": 15,
    "field.color_hidden": 64, "field.color_layers": 3,
    "field.sampling.n_band": 24, "field.sampling.n_uniform": 24,
    "field.sampling.n_importance": 16,
    "train.batch_rays": 4096, "train.eikonal_samples": 0,
}

GRAD_SAMPLES_OPTIONS = (8, 16)  # field.grad_samples timed on the reference config besides the default


def box_room(n: int = 8, height: int = 240, width: int = 320, half: float = 2.0):
    """Frames from inside a box room (analytic z-depth, patterned walls) and its SceneNorm."""
    K = np.array([[0.8 * width, 0, width / 2 - 0.5], [0, 0.8 * width, height / 2 - 0.5], [0, 0, 1]])
    uv = camera.pixel_grid(height, width).reshape(-1, 2)
    d_cam = camera.camera_dirs(K, uv)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    rgb, depth = [], []
    for i in range(n):
        a = 2 * np.pi * i / n
        c2w[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        c2w[i, :3, 3] = [0.3 * np.cos(a), 0.1, 0.3 * np.sin(a)]
        d = d_cam @ c2w[i, :3, :3].T
        o = c2w[i, :3, 3]
        t = np.min((np.sign(d) * half - o) / np.where(np.abs(d) < 1e-9, 1e-9, d), axis=1)
        p = o + t[:, None] * d
        depth.append(t.reshape(height, width))
        rgb.append((127.5 + 127.5 * np.sin(4.0 * p)).reshape(height, width, 3))
    data = TrainData(rgb=np.stack(rgb).astype(np.uint8), depth=np.stack(depth).astype(np.float32),
                     K=np.tile(K, (n, 1, 1)), c2w=c2w)
    return data, SceneNorm(np.zeros(3), half * 1.1, -np.full(3, half), np.full(3, half))


def matmul_gflops(n: int = 2048, reps: int = 5) -> float:
    """float32 n x n matmul rate of this machine, GFLOP/s (best of reps)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    best = min(_timed(lambda: f(a).block_until_ready()) for _ in range(reps))
    return 2 * n ** 3 / best / 1e9


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def step_flops(config) -> float:
    """Estimated FLOPs of one stage-1 train step (see module docstring)."""
    spec = FieldSpec.from_config(config.field)
    samples = int(config.train.batch_rays) * spec.sampling.n_total
    per = 6 * mlp_flops(spec.sdf_dims()) + 3 * mlp_flops(spec.color_dims())
    eik = int(config.train.eikonal_samples) * 6 * mlp_flops(spec.sdf_dims())
    return float(samples * per + eik)


def step_inputs(config, stage: int, data, norm):
    """(initial TrainState, DeviceData) of `stage`'s step on data: stage 2 takes labelled's
    labels and continues a fresh stage-1 field, as the pipeline continues stage 1's."""
    depth_pixels = float(config.train.depth_ray_share) > 0  # the street's LiDAR-pixel share
    if stage == 2:
        from panrecon_jax.config import class_registry

        registry = class_registry(config)
        dev = labelled(data, config).to_device(norm, thing_mask=registry.thing_mask(),
                                               num_instances=int(config.field.max_instances),
                                               depth_pixels=depth_pixels)
        params = loop.initial_params(config, 2, init_params=loop.initial_params(config, 1))
    else:
        dev = data.to_device(norm, depth_pixels=depth_pixels)
        params = loop.initial_params(config, 1)
    state = init_state(params, step_mod.optimizer_for(config, stage=stage), int(config.seed))
    return state, dev


def bench_step(config, data, norm, *, steps: int) -> dict:
    """Compile time and steady-state speed of the stage-1 step of `config`."""
    step_mod._build.cache_clear()
    fn = step_mod.make_train_step(config, stage=1)
    state, dev = step_inputs(config, 1, data, norm)
    t0 = time.perf_counter()
    state, m = fn(state, dev)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    state, m = fn(state, dev)  # one warm step
    jax.block_until_ready(m)
    times, cpu = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        state, m = fn(state, dev)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    step_s = float(np.median(times))
    spec = FieldSpec.from_config(config.field)
    rays = int(config.train.batch_rays)
    return {"step_s": step_s, "step_s_min": float(min(times)), "compile_s": compile_s,
            "step_cpu_s": float(np.median(cpu)),  # CPU-seconds: less sensitive to other jobs
            "train_rays_per_s": rays / step_s,
            "train_samples_per_s": rays * spec.sampling.n_total / step_s,
            "step_gflop": step_flops(config) / 1e9,
            "loss_finite": bool(np.isfinite(float(m["loss"])))}


def labelled(data, config):
    """data with random stage-2 labels and features (only their shapes matter for speed)."""
    from panrecon_jax.config import class_registry

    n, h, w = data.depth.shape
    rng = np.random.default_rng(0)
    classes = class_registry(config).num_classes
    feats = rng.normal(size=(n, h // 14 + 1, w // 14 + 1, int(config.field.feature_dim)))
    return data.with_labels(rng.integers(1, classes + 1, (n, h, w)).astype(np.uint16),
                            rng.integers(0, 5, (n, h, w)).astype(np.uint16),
                            feats.astype(np.float16))


def bench_stage2(data, norm, *, steps: int) -> dict:
    """Median seconds of the default stage-2 step with stage 1's geometry trained and fixed
    (train.stage2_frozen), the two timed in turn in this process (same load on both)."""
    fns, states, dev = {}, {}, None
    for frozen in (False, True):
        config = load_config(str(CONFIGS / "base.py"), {"train.stage2_frozen": frozen})
        states[frozen], dev_of = step_inputs(config, 2, data, norm)
        dev = dev if dev is not None else dev_of  # one copy of the frames for both steps
        fns[frozen] = step_mod.make_train_step(config, stage=2)
        for _ in range(2):  # compile + one warm step
            states[frozen], m = fns[frozen](states[frozen], dev)
            jax.block_until_ready(m)
    times = {False: [], True: []}
    for _ in range(steps):
        for frozen in (False, True):
            t0 = time.perf_counter()
            states[frozen], m = fns[frozen](states[frozen], dev)
            jax.block_until_ready(states[frozen])
            times[frozen].append(time.perf_counter() - t0)
    return {"trained_step_s": float(np.median(times[False])),
            "frozen_step_s": float(np.median(times[True]))}


def _reference_step(data, norm, steps: int) -> dict:
    return bench_step(load_config(str(CONFIGS / "base.py"), REFERENCE), data, norm, steps=steps)


def run_reference_step(*, steps: int = 5) -> dict:
    """bench_step of the reference configuration alone (benchmark.py --pairs)."""
    return _reference_step(*box_room(), steps)


def run_field_benchmarks(*, steps: int = 5) -> dict:
    """All field benchmark figures as a dict (see module docstring)."""
    data, norm = box_room()
    default = load_config(str(CONFIGS / "base.py"))
    out = bench_step(default, data, norm, steps=steps)
    reference = _reference_step(data, norm, steps)
    options = {str(k): bench_step(load_config(str(CONFIGS / "base.py"),
                                             {**REFERENCE, "field.grad_samples": k}),
                                  data, norm, steps=steps) for k in GRAD_SAMPLES_OPTIONS}
    gflops = matmul_gflops()
    for d in (out, reference):
        d["flops_ratio"] = d["step_gflop"] / d["step_s"] / gflops
    out["matmul_gflops"] = gflops
    out["reference"] = reference
    out["reference_grad_samples"] = options  # field.grad_samples options (not the default)
    out["stage2"] = bench_stage2(data, norm, steps=steps)
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["note"] = ("2 shared CPU cores: other jobs may run at the same time; compare ratios "
                   "within one run")
    return out


if __name__ == "__main__":
    print(json.dumps(run_field_benchmarks(), indent=2))
