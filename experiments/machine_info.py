"""The machine a timing was measured on (CPU model, cores), for every benchmark's JSON."""

import os
import platform
from pathlib import Path


def machine() -> dict:
    """CPU model and core count, for the timings."""
    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version()}
