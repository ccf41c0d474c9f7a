"""Profiling: a training stage traces its window of steps; the step summary attributes ops."""

import gzip
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax import profiling
from panrecon_jax.train import loop
from panrecon_jax.train import step as step_mod
from tests.conftest import REPO
from tests.test_train import box_room, make_config

sys.path.insert(0, str(REPO / "experiments"))
import bench_field  # noqa: E402
import profile_step  # noqa: E402


def _steps_in(trace_dir, name: str) -> list[int]:
    (trace,) = list(trace_dir.rglob("perfetto_trace.json.gz"))
    events = json.load(gzip.open(trace))["traceEvents"]
    return sorted(int(e["args"]["step_num"]) for e in events
                  if e.get("name") == name and "step_num" in (e.get("args") or {}))


def test_training_traces_the_steps_after_the_compiling_one(tmp_path):
    config = make_config(**{"train.steps": 8, "pipeline.profile_dir": str(tmp_path / "prof"),
                            "pipeline.profile_steps": 3})
    data, norm = box_room()
    loop.train(config, 1, data, norm, tmp_path / "stage1", progress=False)
    # steps 2, 3, 4 of the 8: the first compiles; the trace closes after its third
    assert _steps_in(tmp_path / "prof" / "stage1", "stage1_step") == [2, 3, 4]
    # a resumed run traces from its own second step
    loop.train(make_config(**{"train.steps": 12, "pipeline.profile_dir": str(tmp_path / "p2"),
                              "pipeline.profile_steps": 2}),
               1, data, norm, tmp_path / "stage1", progress=False)
    assert _steps_in(tmp_path / "p2" / "stage1", "stage1_step") == [10, 11]


def test_no_profile_dir_traces_nothing(tmp_path):
    config = make_config(**{"train.steps": 3})
    assert profiling.profile_root(config) is None
    window = profiling.StepWindow(config, 1, first=2)
    with window.step(2):
        pass
    assert not window.active
    with profiling.stage_trace(make_config(**{"pipeline.profile_dir": str(tmp_path)}),
                               "stage1"):
        pass  # training stages open their own window: nothing here
    assert not list(tmp_path.iterdir())


def _scaled_sum(x):
    return jnp.sum(jnp.sin(x) * 3.0)


def test_ops_are_attributed_to_their_python_function(tmp_path):
    f = jax.jit(jax.grad(_scaled_sum))
    x = jnp.linspace(0.0, 1.0, 1 << 16)
    hlo = f.lower(x).compile().as_text()
    sources = profile_step.hlo_sources(hlo)
    mine = {name for name, (op, src) in sources.items() if src.endswith(":_scaled_sum")}
    assert mine and all("test_profiling.py" in sources[n][1] for n in mine)
    assert profile_step.function_of("/x/panrecon_jax/field/heads.py:mlp_apply") == \
        "field/heads.py:mlp_apply"
    assert profile_step.pass_of("jit(step)/transpose(jvp())/mul") == "backward"
    assert profile_step.pass_of("jit(step)/jvp()/dot_general") == "jvp"
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        for _ in range(3):
            f(x).block_until_ready()
    (trace,) = list(tmp_path.rglob("perfetto_trace.json.gz"))
    module = hlo.split()[1].rstrip(",")
    ops = profile_step.op_seconds(trace, module)
    assert ops and set(ops) <= set(sources) and all(v >= 0 for v in ops.values())
    assert np.isfinite(sum(ops.values()))


def test_step_inputs_carry_the_lidar_pixels_a_street_config_draws_from():
    """profile_step --config configs/synthetic_street.py: its half-LiDAR batch needs them."""
    config = make_config(**{"train.depth_ray_share": 0.5})
    data, norm = box_room()
    for stage in (1, 2):
        state, dev = bench_field.step_inputs(config, stage, data, norm)
        assert dev.depth_pixels is not None and dev.depth_pixels.shape[0] > 0
        _, metrics = step_mod.make_train_step(config, stage=stage)(state, dev)
        assert np.isfinite(float(metrics["loss"]))
    state, dev = bench_field.step_inputs(make_config(), 1, data, norm)
    assert dev.depth_pixels is None  # the uniform draw does not hold the index
