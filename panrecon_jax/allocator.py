"""A fast allocator for XLA's CPU runtime: tcmalloc where installed, else glibc malloc tuned.

XLA's CPU runtime frees and reallocates buffers of tens of MB every train step. With its
defaults, glibc malloc serves those from mmap or from per-thread heaps and hands them back
to the kernel on free, so every step faults in fresh zeroed pages again (measured in
docs/method.md, "Allocator").

- `reexec_with_fast_malloc()`, first thing in an entry point (experiments/reconstruct.py,
  experiments/heldout_depth.py): re-executes the same command once with tcmalloc in
  LD_PRELOAD (`apt-get install libtcmalloc-minimal4`); where tcmalloc is missing, or with
  PANRECON_SYSTEM_MALLOC=1, it stays on the system allocator and tunes it.
- `tune_glibc_malloc()`: one malloc arena, no mmap'd chunks, no trimming (glibc's mallopt,
  in this process), so freed buffers stay in the heap for the next step. Memory that Python
  or XLA frees is reused by the process, not returned to the kernel: the resident size
  stays near its high-water mark, as with tcmalloc. PANRECON_MALLOC_TUNING=0 turns it off.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4",
              "/usr/lib/aarch64-linux-gnu/libtcmalloc_minimal.so.4")
# mallopt(3) parameters of glibc's <malloc.h> and the values set: one arena (per-thread
# heaps were the faulting ones), no chunk by mmap (each free would unmap it), never trim
# the heap's top (-1 disables trimming)
GLIBC_TUNING = {"M_ARENA_MAX": (-8, 1), "M_MMAP_MAX": (-4, 0), "M_TRIM_THRESHOLD": (-1, -1)}
TUNING_ENV = "PANRECON_MALLOC_TUNING"  # "0": keep glibc's defaults
# a preloaded allocator replaces glibc's malloc, so mallopt would tune nothing in use
PRELOADED_ALLOCATORS = ("tcmalloc", "jemalloc", "mimalloc")


def fast_malloc_library() -> str | None:
    """Path of a tcmalloc shared library on this machine, or None."""
    return next((p for p in CANDIDATES if Path(p).is_file()), None)


def _glibc():
    """The process's C library if it is glibc (confstr names a GNU libc version), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):
            return None
        libc = ctypes.CDLL("libc.so.6")
        return libc if hasattr(libc, "mallopt") else None
    except (OSError, ValueError, AttributeError):
        return None


def tune_glibc_malloc() -> dict[str, int]:
    """Apply GLIBC_TUNING with mallopt; returns {name: value} of the settings that took.

    Nothing is done (returns {}) where the C library is not glibc, another allocator is
    preloaded, or PANRECON_MALLOC_TUNING=0. Call it before the first JAX computation: arenas
    made earlier stay in use.
    """
    preload = os.environ.get("LD_PRELOAD", "")
    if os.environ.get(TUNING_ENV) == "0" or any(a in preload for a in PRELOADED_ALLOCATORS):
        return {}
    libc = _glibc()
    if libc is None:
        return {}
    return {name: value for name, (param, value) in GLIBC_TUNING.items()
            if libc.mallopt(ctypes.c_int(param), ctypes.c_int(value)) == 1}


def reexec_with_fast_malloc() -> None:
    """Replace this process with the same command under tcmalloc (once); where tcmalloc is
    missing or PANRECON_SYSTEM_MALLOC=1, tune glibc malloc in this process instead."""
    lib = fast_malloc_library()
    if lib is not None and lib in os.environ.get("LD_PRELOAD", ""):
        return
    if lib is None or os.environ.get("PANRECON_SYSTEM_MALLOC") == "1":
        tune_glibc_malloc()
        return
    env = dict(os.environ)
    env["LD_PRELOAD"] = ":".join(p for p in (env.get("LD_PRELOAD"), lib) if p)
    env["PANRECON_SYSTEM_MALLOC"] = "1"  # never loop, even if the preload does not take
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.argv], env)
