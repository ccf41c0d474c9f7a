"""The project's speed benchmarks in one JSON object, as ratios to the machine's calibration step.

  python experiments/benchmark.py --json                 # calibration, field, geometry, association
  python experiments/benchmark.py --json --run           # + the whole default run, per stage
  python experiments/benchmark.py --json --only=field    # field | geometry | association
  python experiments/benchmark.py --json --only=field --pairs 4   # + paired reference ratios

Machines differ (a 2-vCPU Xeon ran the same step 3-4x slower than a 2-core Zen 4), so the
targets are ratios to the straightforward JAX step of the reference configuration
(`../shared/bench/straightforward_step.py`, or --calibration PATH), measured in this run:
once before the sections and once after, so drift on a shared machine shows. Every
section runs in its own process (clean compile caches, its own peak RSS) under the system
allocator as the project sets it up (glibc malloc tuned in-process, panrecon_jax/allocator.py),
`--allocator untuned` for glibc's own defaults, `--allocator fast` for tcmalloc where installed
(a user's machine may lack it). The calibration script is the shared one, unchanged, so it runs
on glibc's defaults; with the system allocator it runs a second time with the same tuning
(`calibration_tuned`, `ratios_tuned`), which tells the allocator's share of a ratio from the
code's.

Keys: machine {cpu, cores, python, jax}, allocator, malloc_tuning (the mallopt settings the
sections ran with; {} if none; each calibration_tuned run has its own), calibration
{step_s (the mean of the runs), runs [...]}, calibration_tuned, ratios {reference_step,
default_step: calibration step_s / the step's step_s; reference_step_grad_samples_K: the
same with field.grad_samples = K, an option; run_in_calibration_steps: the whole run's
seconds / calibration step_s}, ratios_tuned (the same over calibration_tuned); the field
keys (train_samples_per_s, step_s, compile_s, matmul_gflops, flops_ratio, peak_rss_mib,
reference{...}) and geometry keys (mesh_extract_s_256, ...) top level; "association" (300k
vertices, 300 frames at 640x480); with --run, "run" {total_s, stages {stage: s}, workdir}
with an empty compilation cache (every program compiled), with --warm also "run_warm", the
same run again in a fresh workdir with the cache the first filled; with --pairs N,
"paired_reference" {runs [{order, calibration_step_s, reference_step_s, ratio}], ratio_median,
ratio_min, ratio_max} and ratios.reference_step_paired (its median): the reference step and
the calibration step timed back to back N times, in alternating order, so the machine's drift
between the calibration and the field section does not enter the ratio.
Without the calibration script the ratios are null and the JSON says why.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]  # machine_info; panrecon_jax

from machine_info import machine  # noqa: E402
from panrecon_jax.allocator import TUNING_ENV, fast_malloc_library  # noqa: E402

JAX_CACHE_ENV = ("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE")  # JAX's cache variables
CALIBRATION = HERE.parents[1] / "shared" / "bench" / "straightforward_step.py"
SECTIONS = {
    "field": ("bench_field", "run_field_benchmarks", {}),
    "geometry": ("bench_geometry", "run_geometry_benchmarks", {"resolutions": (256,)}),
    "association": ("bench_association", "run_association_benchmark", {}),
}
REFERENCE_SECTION = "reference"  # the reference step alone: --pairs runs it, not --only
REFERENCE_RUN = ("bench_field", "run_reference_step", {})


def section_env(allocator: str) -> dict:
    """The environment of a measured process: the system allocator (tuned, or glibc's
    defaults for "untuned"), or tcmalloc for "fast" (PANRECON_SYSTEM_MALLOC stops the
    scripts re-executing under it); never the user's JAX compilation cache (compile times
    are measured, and the run gets a cache of its own)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("LD_PRELOAD", TUNING_ENV) and not k.startswith(JAX_CACHE_ENV)}
    env["PANRECON_SYSTEM_MALLOC"] = "1"
    if allocator == "untuned":
        env[TUNING_ENV] = "0"
    lib = fast_malloc_library()
    if allocator == "fast" and lib:
        env["LD_PRELOAD"] = lib
    return env


TUNING_TAG = "@@TUNING@@"  # the prelude's line: the mallopt settings that took


def _tuned_prelude(path: Path) -> str:
    """Python source that puts path and the project first on sys.path and tunes glibc malloc
    (a no-op under tcmalloc or PANRECON_MALLOC_TUNING=0), printing what took."""
    return (f"import json, sys; sys.path[:0] = [{str(path)!r}, {str(HERE.parent)!r}]\n"
            "from panrecon_jax.allocator import tune_glibc_malloc\n"
            f"print({TUNING_TAG!r} + json.dumps(tune_glibc_malloc()), flush=True)\n")


def _tuning_of(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.startswith(TUNING_TAG)]
    return json.loads(lines[-1][len(TUNING_TAG):]) if lines else {}


def run_section(name: str, env: dict) -> dict:
    """Run one section's function in a fresh interpreter and parse its JSON (with the
    process's malloc_tuning)."""
    module, fn, kwargs = REFERENCE_RUN if name == REFERENCE_SECTION else SECTIONS[name]
    code = (_tuned_prelude(HERE) + f"from {module} import {fn}\n"
            f"print('@@JSON@@' + json.dumps({fn}(**{kwargs!r})))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=HERE.parent)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("@@JSON@@")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"benchmark section {name!r} failed (exit {proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    return {**json.loads(lines[-1][len("@@JSON@@"):]), "malloc_tuning": _tuning_of(proc.stdout)}


def paired_reference(script: Path, env: dict, pairs: int) -> dict:
    """The reference step against the calibration step in `pairs` back-to-back pairs, each
    step in its own process, the order alternating (calibration first, then reference
    first): a slow spell of a shared machine lands inside one pair, not between the two
    numbers of a ratio (the sections' ratio compares steps minutes apart)."""
    runs = []
    for i in range(pairs):
        order = ("calibration", "reference") if i % 2 == 0 else ("reference", "calibration")
        step = {what: (run_calibration(script, env) if what == "calibration"
                       else run_section(REFERENCE_SECTION, env))["step_s"] for what in order}
        runs.append({"order": list(order), "calibration_step_s": step["calibration"],
                     "reference_step_s": step["reference"],
                     "ratio": step["calibration"] / step["reference"]})
    ratio = [r["ratio"] for r in runs]
    return {"runs": runs, "ratio_median": statistics.median(ratio), "ratio_min": min(ratio),
            "ratio_max": max(ratio)}


def run_calibration(script: Path, env: dict, *, tuned: bool = False) -> dict:
    """The calibration step's JSON line ({"step_s", "samples_per_s", ...}); tuned: the same
    script as __main__ of a process that tuned glibc malloc first (+ its malloc_tuning)."""
    cmd = [sys.executable, str(script)]
    if tuned:
        cmd = [sys.executable, "-c", _tuned_prelude(script.parent)
               + f"import runpy; sys.argv = [{str(script)!r}]\n"
               f"runpy.run_path({str(script)!r}, run_name='__main__')"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=script.parent)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"calibration {script} failed (exit {proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    out = json.loads(lines[-1])
    return {**out, "malloc_tuning": _tuning_of(proc.stdout)} if tuned else out


def run_default(env: dict, workdir: Path, overrides: list[str], compile_cache: Path) -> dict:
    """Seconds of the whole default run (experiments/reconstruct.py, all stages) per stage,
    its compilation cache in compile_cache (an empty folder: the run compiles everything)."""
    cmd = [sys.executable, str(HERE / "reconstruct.py"), f"--workdir={workdir}",
           f"--config.pipeline.compile_cache_dir={compile_cache}", *overrides]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=HERE.parent)
    timings = workdir / "eval" / "timings.json"
    if proc.returncode != 0 or not timings.is_file():
        raise RuntimeError(f"the default run failed (exit {proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    stages = json.loads(timings.read_text())
    return {"total_s": stages.pop("total"), "stages": stages, "workdir": str(workdir),
            "overrides": overrides}


def ratios(result: dict, calibration: str = "calibration") -> dict:
    """Calibration step_s over each measured step's (and the run's) seconds."""
    cal = result.get(calibration, {}).get("step_s")
    out = {"reference_step": None, "default_step": None, "run_in_calibration_steps": None}
    if not cal:
        return out
    if "reference" in result:
        out["reference_step"] = cal / result["reference"]["step_s"]
    for k, r in result.get("reference_grad_samples", {}).items():
        out[f"reference_step_grad_samples_{k}"] = cal / r["step_s"]
    if "step_s" in result:
        out["default_step"] = cal / result["step_s"]
    if "run" in result:
        out["run_in_calibration_steps"] = result["run"]["total_s"] / cal
    if "run_warm" in result:
        out["warm_run_in_calibration_steps"] = result["run_warm"]["total_s"] / cal
    paired = result.get("paired_reference", {})
    if "ratio_median" in paired and calibration == "calibration":  # against glibc-default steps
        out["reference_step_paired"] = paired["ratio_median"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    ap.add_argument("--only", default="field,geometry,association",
                    help="comma-separated sections: " + ", ".join(SECTIONS))
    ap.add_argument("--run", action="store_true",
                    help="also time the whole default run (experiments/reconstruct.py)")
    ap.add_argument("--warm", action="store_true",
                    help="with --run: run it again in a fresh workdir with the compilation "
                    "cache the first run filled (run_warm)")
    ap.add_argument("--run-workdir", default=None,
                    help="the run's workdir (default: a new temporary folder, removed after)")
    ap.add_argument("--pairs", type=int, default=0,
                    help="also time the reference step against the calibration step in this "
                    "many back-to-back pairs (paired_reference; about a minute each)")
    ap.add_argument("--allocator", default="system", choices=("system", "untuned", "fast"))
    ap.add_argument("--calibration", default=str(CALIBRATION),
                    help="the straightforward step script (JSON line with step_s)")
    ap.add_argument("overrides", nargs="*", help="--config.key=value for the default run "
                    "(after --)")
    a = ap.parse_args()
    names = [s.strip() for s in a.only.split(",") if s.strip()]
    if REFERENCE_SECTION in names:
        ap.error(f"{REFERENCE_SECTION!r} is timed by --pairs N, not as a section of --only")
    bad = [s for s in names if s not in SECTIONS]
    if bad:
        ap.error(f"unknown sections {bad}; choose from {list(SECTIONS)}")
    if a.pairs < 0:
        ap.error(f"--pairs must be >= 0, got {a.pairs}")
    say = (lambda m: None) if a.json else (lambda m: print(m, file=sys.stderr, flush=True))
    if a.warm and not a.run:
        ap.error("--warm times the run again: it needs --run")
    if a.allocator == "fast" and fast_malloc_library() is None:
        ap.error("--allocator fast: no tcmalloc on this machine "
                 "(apt-get install libtcmalloc-minimal4)")
    env = section_env(a.allocator)
    import jax

    result: dict = {"machine": {**machine(), "jax": jax.__version__},
                    "allocator": env.get("LD_PRELOAD", "system malloc" + (
                        ", glibc defaults" if a.allocator == "untuned" else ""))}
    script = Path(a.calibration)
    runs, runs_tuned = [], []

    def calibrate():
        if script.is_file():
            say(f"calibration step ({script}) ...")
            runs.append(run_calibration(script, env))
            if a.allocator == "system":
                runs_tuned.append(run_calibration(script, env, tuned=True))

    calibrate()
    for name in names:
        say(f"running {name} ...")
        section = run_section(name, env)
        result["malloc_tuning"] = section.pop("malloc_tuning")  # the same in every section
        if name == "association":
            result["association"] = section
        else:
            clash = set(section) & set(result)
            result.update({(f"{name}_{k}" if k in clash else k): v for k, v in section.items()})
    if a.run:
        say("the whole default run ...")
        with tempfile.TemporaryDirectory(prefix="panrecon_bench_run_") as tmp:
            cache = Path(tmp) / "xla"  # empty: the timed run compiles all it runs
            workdir = Path(a.run_workdir) if a.run_workdir else Path(tmp) / "run"
            result["run"] = run_default(env, workdir, a.overrides, cache)
            if a.warm:
                say("the whole default run again, its programs in the compilation cache ...")
                result["run_warm"] = run_default(env, Path(tmp) / "run_warm", a.overrides,
                                                 cache)
    calibrate()
    if a.pairs and script.is_file():
        say(f"{a.pairs} pairs of calibration and reference steps ...")
        result["paired_reference"] = paired_reference(script, env, a.pairs)
    elif a.pairs:
        result["paired_reference"] = {"note": f"{script} not found: no pairs"}

    def mean_step(rs):
        return sum(r["step_s"] for r in rs) / len(rs)

    if runs:
        result["calibration"] = {"script": str(script), "step_s": mean_step(runs), "runs": runs}
    else:
        result["calibration"] = {"script": str(script), "step_s": None,
                                 "note": f"{script} not found: no ratios (pass --calibration)"}
    result["ratios"] = ratios(result)
    if runs_tuned:
        result["calibration_tuned"] = {"step_s": mean_step(runs_tuned), "runs": runs_tuned}
        result["ratios_tuned"] = ratios(result, "calibration_tuned")
    print(json.dumps(result, indent=None if a.json else 2))


if __name__ == "__main__":
    main()
