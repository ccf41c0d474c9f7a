"""Where the time of a train step goes: a jax.profiler trace, summed by source module.

  python experiments/profile_step.py [--reference] [--stage 2] [--steps 5] [--json]
                                      [--trace_dir DIR] [--top 15] [--config CONFIG]

Traces `--steps` steady-state steps of the stage-1 (or stage-2) step on bench_field's box
room, in the CPU default configuration or the fixed reference one (`--reference`:
bench_field.REFERENCE), or another config's step on the same frames (`--config
configs/synthetic_street.py`: the street's settings, e.g. every sample's SDF gradient), and sums the XLA ops' own time from the trace's Perfetto JSON.
Each op is attributed through the compiled HLO's metadata to the project module whose line
produced it (`field/hash_encoding.py`, `field/heads.py`, `field/render.py`, `field/losses.py`,
optax, ...) and to its pass: `forward`, `backward` (ops under JAX's `transpose`, the
gradient of the loss) or `jvp` (the SDF's point gradient for normals and the eikonal, and
its own backward). Keys: step_s (median of the traced steps, wall, trace on), ops_s (the
summed op time per step; above step_s when ops run on both cores at once), by_module,
by_pass, by_function_pass (module:function and pass), top_ops: {name: seconds per
step}, trace_dir. The trace itself
(`--trace_dir`, TensorBoard / XProf, or its perfetto_trace.json.gz in ui.perfetto.dev)
holds the timeline. A pipeline run traces its stages with `--config.pipeline.profile_dir`.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]  # bench_field; panrecon_jax

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench_field import CONFIGS, REFERENCE, box_room, step_inputs  # noqa: E402
from panrecon_jax.config import load_config  # noqa: E402
from panrecon_jax.train import step as step_mod  # noqa: E402

_META = re.compile(r'^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{([^}]*)\}')
_FIELD = re.compile(r'(\w+)=(?:"((?:[^"\\]|\\.)*)"|(\d+))')
_TABLES = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")


def _tables(lines: list[str]) -> dict[str, dict[int, str]]:
    """The compiled HLO text's source tables: {table: {id: rest of the line}}."""
    out: dict[str, dict[int, str]] = {t: {} for t in _TABLES}
    current = None
    for line in lines:
        if line in _TABLES:
            current = line
        elif current and re.match(r"^\d+ ", line):
            k, rest = line.split(" ", 1)
            out[current][int(k)] = rest
        elif line.strip():
            current = None
    return out


def _fields(text: str) -> dict[str, str]:
    return {k: a or b for k, a, b in _FIELD.findall(text)}


def hlo_sources(hlo_text: str) -> dict[str, tuple[str, str]]:
    """{instruction name: (op_name, "file:function")} from compiled HLO text's metadata
    (the innermost Python frame of the instruction's stack_frame_id)."""
    lines = hlo_text.splitlines()
    t = _tables(lines)
    files = {k: v.strip('"') for k, v in t["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in t["FunctionNames"].items()}
    locs = {k: _fields(v) for k, v in t["FileLocations"].items()}
    frames = {k: _fields(v) for k, v in t["StackFrames"].items()}

    def where(frame_id: int) -> str:
        loc = locs.get(int(frames.get(frame_id, {}).get("file_location_id", 0)), {})
        return (f"{files.get(int(loc.get('file_name_id', 0)), '')}:"
                f"{funcs.get(int(loc.get('function_name_id', 0)), '')}")

    out = {}
    for line in lines:
        m = _META.match(line)
        if m:
            meta = _fields(m.group(2))
            out[m.group(1)] = (meta.get("op_name", ""),
                               where(int(meta["stack_frame_id"])) if "stack_frame_id" in meta
                               else "")
    return out


def module_of(source: str) -> str:
    """A short name for an op's source "file:function": the project module, or the library."""
    path, _, func = source.rpartition(":")
    if "panrecon_jax/" in path:
        return path.split("panrecon_jax/", 1)[1]
    for lib in ("optax", "flax", "jax"):
        if f"/{lib}/" in path:
            return lib
    return path.rsplit("/", 1)[-1] or "(no source)"


def function_of(source: str) -> str:
    """module_of with the function: "field/hash_encoding.py:encode"."""
    return f"{module_of(source)}:{source.rpartition(':')[2]}"


def pass_of(op_name: str) -> str:
    """forward | backward (under transpose: the loss gradient) | jvp (the point gradient)."""
    if "transpose(" in op_name:
        return "backward"
    if "jvp(" in op_name:
        return "jvp"
    return "forward"


def op_seconds(trace_json: Path, module: str) -> dict[str, float]:
    """Total seconds of each XLA op of HLO module `module` in a Perfetto trace."""
    events = json.load(gzip.open(trace_json))["traceEvents"]
    total: dict[str, float] = collections.defaultdict(float)
    for e in events:
        args = e.get("args") or {}
        if e.get("ph") == "X" and args.get("hlo_module") == module and "hlo_op" in args:
            total[args["hlo_op"]] += float(e.get("dur", 0.0)) * 1e-6  # trace times are in us
    return dict(total)


def _step_and_state(stage: int, reference: bool, config_path: str):
    config = load_config(config_path, REFERENCE if reference else {})
    state, dev = step_inputs(config, stage, *box_room())
    return step_mod.make_train_step(config, stage=stage), state, dev


def profile(*, stage: int = 1, reference: bool = False, steps: int = 5,
            trace_dir: str | None = None, top: int = 15,
            config_path: str = str(CONFIGS / "base.py")) -> dict:
    fn, state, dev = _step_and_state(stage, reference, config_path)
    hlo = fn.lower(state, dev).compile().as_text()
    for _ in range(2):  # compile + one warm step
        state, m = fn(state, dev)
        jax.block_until_ready(m)
    trace_dir = trace_dir or tempfile.mkdtemp(prefix="panrecon_profile_")
    times = []
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for i in range(steps):
            t0 = time.perf_counter()
            with jax.profiler.StepTraceAnnotation(f"stage{stage}_step", step_num=i):
                state, m = fn(state, dev)
                jax.block_until_ready(state)
            times.append(time.perf_counter() - t0)
    trace = max(Path(trace_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    module = re.search(r"HloModule (\S+?)[,\s]", hlo).group(1)
    ops = op_seconds(trace, module)
    sources = hlo_sources(hlo)
    by = {k: collections.defaultdict(float) for k in ("module", "pass", "function_pass")}
    for name, sec in ops.items():
        op_name, src = sources.get(name, ("", ""))
        kind = pass_of(op_name)
        for key, label in (("module", module_of(src)), ("pass", kind),
                           ("function_pass", f"{function_of(src)} {kind}")):
            by[key][label] += sec / steps

    def ranked(d: dict) -> dict:
        return {k: round(v, 4) for k, v in sorted(d.items(), key=lambda kv: -kv[1])}

    return {"stage": stage, "config": ("reference " if reference else "") + Path(config_path).stem,
            "steps": steps, "step_s": float(np.median(times)),
            "ops_s": round(sum(ops.values()) / steps, 4),
            "by_module": ranked(by["module"]), "by_pass": ranked(by["pass"]),
            "by_function_pass": dict(list(ranked(by["function_pass"]).items())[:top]),
            "top_ops": dict(list(ranked({k: v / steps for k, v in ops.items()}).items())[:top]),
            "trace_dir": str(trace_dir)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stage", type=int, default=1, choices=(1, 2))
    ap.add_argument("--reference", action="store_true", help="the fixed reference config")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--trace_dir", default=None, help="keep the trace here (default: a "
                    "temporary folder, printed)")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--config", default=str(CONFIGS / "base.py"),
                    help="the config whose step to trace (the box room's frames either way)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = profile(stage=a.stage, reference=a.reference, steps=a.steps, trace_dir=a.trace_dir,
                  top=a.top, config_path=a.config)
    if a.json:
        print(json.dumps(out, indent=2))
        return
    print(f"stage-{out['stage']} step, {out['config']} config: {out['step_s']:.3f} s a step "
          f"(median of {out['steps']}, traced); XLA op time {out['ops_s']:.3f} s a step")
    for key in ("by_pass", "by_module", "by_function_pass", "top_ops"):
        print(f"\n{key}:")
        for k, v in out[key].items():
            print(f"  {v:8.4f} s  {100 * v / max(out['ops_s'], 1e-12):5.1f} %  {k}")
    print(f"\ntrace: {out['trace_dir']}")


if __name__ == "__main__":
    main()
