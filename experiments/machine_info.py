"""The machine a timing was measured on (CPU model, cores), for every benchmark's JSON."""

import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # panrecon_jax

from panrecon_jax.compile_cache import cpuinfo_fields, machine_tag  # noqa: E402


def machine() -> dict:
    """CPU model, family and core count, for the timings: two CPUs may share a model name
    ("AMD EPYC") and still differ in speed and in the floats XLA's code gives (README,
    "Benchmarks"); cpu_tag names the instruction set (the compilation cache's folder)."""
    fields = cpuinfo_fields()
    return {"cpu": fields.get("model name") or platform.processor() or "",
            "cpu_family": fields.get("cpu family", ""), "cpu_model_number": fields.get("model", ""),
            "cpu_tag": machine_tag(), "cores": os.cpu_count(),
            "python": platform.python_version()}
