"""Test set-up: CPU only, loud rank promotion, derandomised hypothesis in CI."""

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from panrecon_jax.allocator import tune_glibc_malloc  # noqa: E402

tune_glibc_malloc()  # before any JAX computation: the tests' steps run as fast as the scripts'

from panrecon_jax import compile_cache  # noqa: E402
from panrecon_jax.config import base_defaults  # noqa: E402

# one compilation cache for the session's processes (the xdist workers, the CLI tests' runs),
# apart from the runs' and in the user's own home (JAX runs what it holds), with the runs'
# size and time settings; a user's own JAX cache settings win
if not os.environ.get(compile_cache.JAX_ENV):  # read by JAX at import, below
    os.environ.update({name.upper(): str(value) for name, value in compile_cache.jax_settings(
        base_defaults(), str(Path.home() / ".cache" / "panrecon_jax" / "tests_xla")).items()})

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
