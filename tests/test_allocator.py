"""The tcmalloc re-exec (once, with the library preloaded, never where it is missing) and the
glibc malloc tuning where tcmalloc is not used."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from panrecon_jax import allocator


def _record(monkeypatch, lib):
    calls = []
    monkeypatch.setattr(allocator, "fast_malloc_library", lambda: lib)
    monkeypatch.setattr(os, "execve", lambda exe, argv, env: calls.append((exe, argv, env)))
    return calls


def test_reexec_preloads_the_library_once(monkeypatch):
    monkeypatch.delenv("PANRECON_SYSTEM_MALLOC", raising=False)
    monkeypatch.setenv("LD_PRELOAD", "/other.so")
    calls = _record(monkeypatch, "/lib/tcmalloc.so")
    allocator.reexec_with_fast_malloc()
    assert len(calls) == 1
    env = calls[0][2]
    assert env["LD_PRELOAD"] == "/other.so:/lib/tcmalloc.so"
    assert env["PANRECON_SYSTEM_MALLOC"] == "1"  # the child does not re-exec again
    monkeypatch.setenv("LD_PRELOAD", env["LD_PRELOAD"])
    allocator.reexec_with_fast_malloc()  # already preloaded: no second exec
    assert len(calls) == 1


def test_no_reexec_without_the_library_or_when_opted_out(monkeypatch):
    monkeypatch.delenv("LD_PRELOAD", raising=False)
    calls = _record(monkeypatch, None)
    allocator.reexec_with_fast_malloc()
    calls_opt = _record(monkeypatch, "/lib/tcmalloc.so")
    monkeypatch.setenv("PANRECON_SYSTEM_MALLOC", "1")
    allocator.reexec_with_fast_malloc()
    assert calls == [] and calls_opt == []


def test_the_system_allocator_is_tuned_where_tcmalloc_is_not_used(monkeypatch):
    tuned = []
    monkeypatch.setattr(allocator, "tune_glibc_malloc", lambda: tuned.append(1) or {})
    monkeypatch.delenv("LD_PRELOAD", raising=False)
    missing = _record(monkeypatch, None)
    allocator.reexec_with_fast_malloc()  # no tcmalloc here: tune glibc
    assert missing == []
    calls = _record(monkeypatch, "/lib/tcmalloc.so")
    monkeypatch.setenv("PANRECON_SYSTEM_MALLOC", "1")
    allocator.reexec_with_fast_malloc()  # opted out of tcmalloc: tune glibc
    monkeypatch.setenv("LD_PRELOAD", "/lib/tcmalloc.so")
    allocator.reexec_with_fast_malloc()  # the re-executed child under tcmalloc: nothing
    assert tuned == [1, 1] and calls == []


def test_tuning_is_skipped_when_turned_off_or_under_tcmalloc(monkeypatch):
    monkeypatch.setenv("PANRECON_MALLOC_TUNING", "0")
    assert allocator.tune_glibc_malloc() == {}
    monkeypatch.delenv("PANRECON_MALLOC_TUNING")
    monkeypatch.setenv("LD_PRELOAD", "/usr/lib/libtcmalloc_minimal.so.4")
    assert allocator.tune_glibc_malloc() == {}


# allocate, touch and free a 64 MiB block n times, in this thread and in a second one (glibc
# gives each thread its own arena); print the page faults each took per block
_FAULTS = """
import ctypes, json, resource, sys, threading
sys.path.insert(0, {repo!r})
from panrecon_jax.allocator import tune_glibc_malloc
tuning = tune_glibc_malloc()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
size, n, out = 64 << 20, 20, {{}}

def blocks(name):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(n):
        p = libc.malloc(size)
        ctypes.memset(p, 1, size)
        libc.free(p)
    out[name] = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / n

blocks("main")
worker = threading.Thread(target=blocks, args=("thread",))
worker.start()
worker.join()
print(json.dumps({{"tuning": tuning, **out}}))
"""


@pytest.mark.skipif(allocator._glibc() is None, reason="glibc's mallopt only")
def test_tuned_glibc_keeps_a_freed_block_for_the_next_allocation():
    """XLA's step frees and reallocates large buffers: untuned, each one is a fresh mmap whose
    pages fault in again; tuned, the next block reuses the first one's pages, in any thread.
    Compared as a ratio: with transparent huge pages a fault maps 2 MiB, not one page."""
    code = _FAULTS.format(repo=str(Path(__file__).resolve().parents[1]))
    env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}

    def faults(tuning: str) -> dict:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env={**env, "PANRECON_MALLOC_TUNING": tuning}, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    untuned, tuned = faults("0"), faults("1")
    assert untuned["tuning"] == {} and set(tuned["tuning"]) == set(allocator.GLIBC_TUNING)
    for where in ("main", "thread"):
        assert untuned[where] > 10 * max(tuned[where], 1.0), (where, untuned, tuned)
