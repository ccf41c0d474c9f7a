"""The tcmalloc re-exec: once, with the library preloaded, never where it is missing."""

import os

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
