"""The project's benchmarks in one JSON object: train step, meshing, association.

  python experiments/benchmark.py --json                 # everything (~5-10 min on 2 cores)
  python experiments/benchmark.py --json --only=field    # field | geometry | association

Each section runs in its own process (clean compile caches and an honest peak RSS). Field
keys (train_samples_per_s, train_rays_per_s, compile_s, matmul_gflops, flops_ratio,
peak_rss_mib, reference{...}) and geometry keys (mesh_extract_s_256, ...) are top level;
the association benchmark (300k vertices, 300 frames at 640x480) is under "association".
Ratios measured within one run are what to compare across machines.
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from panrecon_jax.allocator import fast_malloc_library  # noqa: E402
SECTIONS = {
    "field": ("bench_field", "run_field_benchmarks", {}),
    "geometry": ("bench_geometry", "run_geometry_benchmarks", {"resolutions": (256,)}),
    "association": ("bench_association", "run_association_benchmark", {}),
}


def run_section(name: str) -> dict:
    """Run one section's function in a fresh interpreter and parse its JSON."""
    module, fn, kwargs = SECTIONS[name]
    code = (f"import json, sys; sys.path[:0] = [{str(HERE)!r}, {str(HERE.parent)!r}]\n"
            f"from {module} import {fn}\n"
            f"print('@@JSON@@' + json.dumps({fn}(**{kwargs!r})))")
    env = dict(os.environ)
    lib = fast_malloc_library()
    if lib and "LD_PRELOAD" not in env:
        env["LD_PRELOAD"] = lib  # 1.4-1.5x on the step where present; correct without
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=HERE.parent)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("@@JSON@@")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"benchmark section {name!r} failed (exit {proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    out = json.loads(lines[-1][len("@@JSON@@"):])
    out.setdefault("allocator", env.get("LD_PRELOAD", "system malloc"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    ap.add_argument("--only", default="field,geometry,association",
                    help="comma-separated sections: " + ", ".join(SECTIONS))
    a = ap.parse_args()
    names = [s.strip() for s in a.only.split(",") if s.strip()]
    bad = [s for s in names if s not in SECTIONS]
    if bad:
        ap.error(f"unknown sections {bad}; choose from {list(SECTIONS)}")
    result: dict = {}
    for name in names:
        if not a.json:
            print(f"running {name} ...", file=sys.stderr)
        section = run_section(name)
        if name == "association":
            result["association"] = section
        else:
            clash = set(section) & set(result) - {"allocator", "backend"}
            result.update({(f"{name}_{k}" if k in clash else k): v for k, v in section.items()})
    print(json.dumps(result, indent=None if a.json else 2))


if __name__ == "__main__":
    main()
