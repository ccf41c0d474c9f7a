"""Run a script under tcmalloc where the machine has it: 1.4-1.5x on the CPU train step.

XLA's CPU runtime allocates and frees many short-lived buffers per step; glibc malloc is
slow at that. The allocator must be preloaded before the process starts, so a script calls
`reexec_with_fast_malloc()` first thing: it re-executes the same command once with
LD_PRELOAD set (nothing changes where the library is missing, already preloaded, or
PANRECON_SYSTEM_MALLOC=1). Install it with `apt-get install libtcmalloc-minimal4`.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4",
              "/usr/lib/aarch64-linux-gnu/libtcmalloc_minimal.so.4")


def fast_malloc_library() -> str | None:
    """Path of a tcmalloc shared library on this machine, or None."""
    return next((p for p in CANDIDATES if Path(p).is_file()), None)


def reexec_with_fast_malloc() -> None:
    """Replace this process with the same command under tcmalloc (once; no-op if unavailable)."""
    lib = fast_malloc_library()
    if (lib is None or os.environ.get("PANRECON_SYSTEM_MALLOC") == "1"
            or lib in os.environ.get("LD_PRELOAD", "")):
        return
    env = dict(os.environ)
    env["LD_PRELOAD"] = ":".join(p for p in (env.get("LD_PRELOAD"), lib) if p)
    env["PANRECON_SYSTEM_MALLOC"] = "1"  # never loop, even if the preload does not take
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.argv], env)
