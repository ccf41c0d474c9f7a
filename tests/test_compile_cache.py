"""The persistent compilation cache: one folder per machine, off on request, and a second
process loads what the first compiled instead of compiling it."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import pytest
from jax.experimental.compilation_cache import compilation_cache

from panrecon_jax import compile_cache
from panrecon_jax.config import load_config
from tests.conftest import REPO


@pytest.fixture
def restore_jax_cache(monkeypatch):
    """Leave JAX's cache settings as the session had them (conftest's test cache)."""
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_compilation_cache_max_size")
    before = {k: getattr(jax.config, k) for k in keys}
    monkeypatch.delenv(compile_cache.JAX_ENV, raising=False)
    yield
    compilation_cache.reset_cache()
    for k, v in before.items():
        jax.config.update(k, v)


def _config(**pipeline):
    config = load_config(str(REPO / "configs" / "smoke.py"))
    for key, value in pipeline.items():
        config.pipeline[key] = value
    return config


def test_the_cache_is_a_folder_per_machine_under_the_configured_root(tmp_path,
                                                                        restore_jax_cache):
    path = compile_cache.enable(_config(compile_cache_dir=str(tmp_path), compile_cache_gib=0.5,
                                        compile_cache_min_s=0.0))
    assert path == tmp_path / compile_cache.machine_tag() and path.is_dir()
    assert jax.config.jax_compilation_cache_dir == str(path)
    assert jax.config.jax_compilation_cache_max_size == 2 ** 29
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0


def test_an_empty_folder_turns_the_cache_off(tmp_path, restore_jax_cache):
    assert compile_cache.enable(_config(compile_cache_dir=str(tmp_path))) is not None
    assert compile_cache.enable(_config(compile_cache_dir="")) is None
    assert not jax.config.jax_compilation_cache_dir  # off, though it was on in this process


def test_new_settings_on_the_same_folder_take_effect(tmp_path, restore_jax_cache):
    compile_cache.enable(_config(compile_cache_dir=str(tmp_path), compile_cache_gib=0.5))
    compile_cache.enable(_config(compile_cache_dir=str(tmp_path), compile_cache_gib=1.0))
    assert jax.config.jax_compilation_cache_max_size == 2 ** 30


def test_the_users_own_jax_cache_folder_wins(tmp_path, monkeypatch, restore_jax_cache):
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))  # as JAX read it
    monkeypatch.setenv(compile_cache.JAX_ENV, str(tmp_path / "mine"))
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    path = compile_cache.enable(_config(compile_cache_dir=str(tmp_path / "config"),
                                        compile_cache_min_s=before + 1.0))
    assert path == tmp_path / "mine" and not (tmp_path / "config").exists()
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "mine")
    assert jax.config.jax_persistent_cache_min_compile_time_secs == before


def test_a_folder_that_cannot_be_made_runs_without_the_cache(tmp_path, restore_jax_cache):
    (tmp_path / "file").write_text("not a folder")
    said = []
    assert compile_cache.enable(_config(compile_cache_dir=str(tmp_path / "file")),
                                log=said.append) is None
    assert "compile_cache_dir" in said[0] and "without the compilation cache" in said[0]


def test_machines_with_other_cpu_features_get_other_folders(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    monkeypatch.setattr(compile_cache, "CPUINFO", info)
    tags = []
    for flags in ("fpu sse2 avx2", "avx2 sse2 fpu", "fpu sse2 avx2 avx512f"):
        info.write_text(f"processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: {flags}\n")
        tags.append(compile_cache.machine_tag())
    assert tags[0] == tags[1] != tags[2]  # the same flags in any order: the same machine


def test_benchmarks_name_the_cpu_family_of_the_first_processor(tmp_path, monkeypatch):
    """Two CPUs sold under one model name ("AMD EPYC") differ in family and in speed: the
    benchmarks' machine record carries the first processor's family and model number."""
    monkeypatch.syspath_prepend(str(REPO / "experiments"))
    from machine_info import machine

    info = tmp_path / "cpuinfo"
    monkeypatch.setattr(compile_cache, "CPUINFO", info)
    block = "processor\t: {n}\nmodel name\t: AMD EPYC\ncpu family\t: {fam}\nmodel\t\t: {mod}\n"
    info.write_text(block.format(n=0, fam=26, mod=2) + "\n" + block.format(n=1, fam=25, mod=1))
    record = machine()
    assert (record["cpu"], record["cpu_family"], record["cpu_model_number"]) == ("AMD EPYC", "26", "2")
    assert record["cpu_tag"] == compile_cache.machine_tag()
    monkeypatch.setattr(compile_cache, "CPUINFO", tmp_path / "absent")
    assert compile_cache.cpuinfo_fields() == {} and machine()["cpu_family"] == ""


CHILD = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {repo!r})
    import jax, jax.numpy as jnp, jax.monitoring as mon
    from panrecon_jax import compile_cache
    from panrecon_jax.config import load_config
    seen = []
    mon.register_event_listener(lambda event, **kw: seen.append(event))
    config = load_config({repo!r} + "/configs/smoke.py")
    config.pipeline.compile_cache_dir = {root!r}
    config.pipeline.compile_cache_min_s = 0.0
    compile_cache.enable(config)
    def f(x):
        for i in range(40):
            x = jnp.sin(x @ x.T) + i
        return x
    jax.block_until_ready(jax.jit(f)(jnp.ones((64, 64))))
    print(json.dumps({{"hits": seen.count("/jax/compilation_cache/cache_hits"),
                      "misses": seen.count("/jax/compilation_cache/cache_misses")}}))
""")


def test_a_second_process_loads_the_program_the_first_compiled(tmp_path):
    script = CHILD.format(repo=str(REPO), root=str(tmp_path))
    env = {k: v for k, v in os.environ.items() if k != compile_cache.JAX_ENV}
    runs = [json.loads(subprocess.run([sys.executable, "-c", script], env=env, check=True,
                                      capture_output=True, text=True).stdout.splitlines()[-1])
            for _ in range(2)]
    assert runs[0]["hits"] == 0 and runs[0]["misses"] >= 1
    assert runs[1]["hits"] >= 1 and runs[1]["misses"] == 0
    assert any((tmp_path / compile_cache.machine_tag()).iterdir())
