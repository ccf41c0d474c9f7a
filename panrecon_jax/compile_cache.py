"""JAX's persistent compilation cache for the pipeline's runs (config.pipeline.compile_cache_dir).

Every process compiles the train steps, the sphere trace and the head queries again: a
default run on 2 cores is about 34 s shorter with them from the cache (README,
"Benchmarks"). With the cache on, a later run with the same shapes on the same machine
loads the executables from disk instead of compiling.

The cache is the user's and the machine's: one folder per CPU (model and feature flags),
because XLA compiles CPU code for the host's instruction set and a shared home folder may be
read by machines with others. JAX treats the cache as trusted code: it must not be a folder
other users can write to. A user's own JAX_COMPILATION_CACHE_DIR wins over the config, with
the rest of their JAX cache settings.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path
from typing import Callable

CPUINFO = Path("/proc/cpuinfo")
JAX_ENV = "JAX_COMPILATION_CACHE_DIR"


def cpuinfo_fields() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo ("model name", "cpu family", "flags",
    ...); {} where there is none (not Linux). CPUs of one model name differ in family."""
    fields: dict[str, str] = {}
    try:
        for line in CPUINFO.read_text(errors="replace").splitlines():
            key, sep, value = line.partition(":")
            if sep and key.strip() not in fields:
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


def _cpu_description() -> str:
    """The CPU's model name and feature flags (Linux), else what `platform` knows of it."""
    fields = cpuinfo_fields()
    model = fields.get("model name", "")
    flags = " ".join(sorted((fields.get("flags") or fields.get("Features") or "").split()))
    return "|".join((platform.machine(), model or platform.processor(), flags))


def machine_tag() -> str:
    """Folder name of this machine's cache: 16 hex digits of its CPU description."""
    return hashlib.sha256(_cpu_description().encode()).hexdigest()[:16]


def jax_settings(config, folder: str | None) -> dict:
    """JAX's config options (name -> value) for config.pipeline's cache in folder (None: off);
    the same names upper-cased are their environment variables."""
    if folder is None:
        return {"jax_compilation_cache_dir": None}
    return {"jax_compilation_cache_dir": folder,
            "jax_persistent_cache_min_compile_time_secs": float(config.pipeline.compile_cache_min_s),
            "jax_compilation_cache_max_size": int(float(config.pipeline.compile_cache_gib) * 2 ** 30)}


def enable(config, log: Callable[[str], None] = print) -> Path | None:
    """Turn the cache on for this process as config.pipeline says; the folder in use, or None.

    Call before the first compilation you want cached (pipeline.run does, before any stage).
    An empty compile_cache_dir turns it off; a folder that cannot be made leaves it off with
    a message, since the run only goes slower without it. Settings that differ from the
    ones in use reopen the cache (JAX reads the size limit when it opens it).
    """
    import jax

    if os.environ.get(JAX_ENV):  # the user's JAX settings, as they made them
        in_use = jax.config.jax_compilation_cache_dir
        return Path(in_use) if in_use else None
    root = str(config.pipeline.compile_cache_dir)
    path = Path(root).expanduser() / machine_tag() if root else None
    if path is not None:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            log(f"  config.pipeline.compile_cache_dir: cannot make {path} ({e.strerror}); "
                "running without the compilation cache")
            path = None
    _apply(jax, jax_settings(config, None if path is None else str(path)))
    return path


def _apply(jax, wanted: dict) -> None:
    """Set JAX's cache options `wanted` (jax_settings), reopening the cache if any changed."""
    from jax.experimental.compilation_cache import compilation_cache

    if all(getattr(jax.config, k) == v for k, v in wanted.items()):
        return
    compilation_cache.reset_cache()  # a cache opened earlier keeps its folder and size
    for key, value in wanted.items():
        jax.config.update(key, value)
