"""Test set-up: CPU only, loud rank promotion, derandomised hypothesis in CI."""

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# one compilation cache for the session's processes (the xdist workers, the CLI tests' runs),
# apart from the runs' (config.pipeline.compile_cache_dir) and in the user's own home (JAX
# runs what it holds); a user's own JAX cache settings win
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    os.environ.update({
        "JAX_COMPILATION_CACHE_DIR": str(Path.home() / ".cache" / "panrecon_jax" / "tests_xla"),
        "JAX_COMPILATION_CACHE_MAX_SIZE": str(2 << 30),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.3"})
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from panrecon_jax.allocator import tune_glibc_malloc  # noqa: E402

tune_glibc_malloc()  # before any JAX computation: the tests' steps run as fast as the scripts'

import jax  # noqa: E402
from hypothesis import settings  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

settings.register_profile("ci", deadline=None, derandomize=True, max_examples=25,
                          print_blob=True)
settings.register_profile("dev", deadline=None, max_examples=25)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

SHARED = REPO.parent / "shared"
REDKITCHEN = SHARED / "data" / "redkitchen-50"


def load_experiment(name: str):
    """experiments/<name>.py as a module (the scripts are not a package, so tests load them)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
