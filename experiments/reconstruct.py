"""The main job: the whole two-stage pipeline over one workdir.

  python experiments/reconstruct.py                      # synthetic room -> runs/synthetic_room/
  python experiments/reconstruct.py --config configs/synthetic_street.py
  python experiments/reconstruct.py --config configs/smoke.py --workdir /tmp/smoke \
      --config.train.steps=100 --config.pipeline.stop_after=stage1

Re-running the same command on the same workdir continues a killed run. Bad inputs (files,
config values, a workdir in use) are printed as `error: ...` lines and exit with status 2;
`--verbose` or PANRECON_TRACEBACK=1 shows the Python traceback.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from panrecon_jax.allocator import reexec_with_fast_malloc  # noqa: E402

if __name__ == "__main__":
    reexec_with_fast_malloc()  # tcmalloc where present, else glibc tuned: ~1.6x on the step

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

TRACEBACK_ENV = "PANRECON_TRACEBACK"
_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/synthetic_room.py", "Experiment config file (configs/*.py[:arg]).",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "", "Run folder (default runs/<config name>).")
_VERBOSE = flags.DEFINE_bool("verbose", False, "Show the Python traceback of input errors "
                             f"(also {TRACEBACK_ENV}=1).")


def _show_tracebacks() -> bool:
    return os.environ.get(TRACEBACK_ENV) == "1" or "--verbose" in sys.argv


def _fail(message: str) -> None:
    """Print a user error as `error:` lines on stderr, no traceback, and exit with status 2."""
    for line in str(message).strip().splitlines() or ["(no message)"]:
        print(f"error: {line}", file=sys.stderr)
    sys.exit(2)


def _parse_flags(argv):
    """absl flag parsing, with a misspelt or mistyped config override said in one line."""
    try:
        return flags.FLAGS(argv)
    except (flags.Error, KeyError, AttributeError, TypeError, ValueError) as e:
        if _show_tracebacks():
            raise
        text = e
        while isinstance(text, BaseException) and text.args:  # ml_collections nests KeyErrors
            text = text.args[0]
        lines = str(text).splitlines() or [""]
        if isinstance(e, (KeyError, AttributeError)):
            _fail(f"command line: config has no key {lines[0]} ({' '.join(lines[1:])})")
        _fail(f"command line: {' '.join(lines)}")


def main(argv):
    del argv
    from panrecon_jax import pipeline
    from panrecon_jax.errors import UserInputError

    config = _CONFIG.value
    if _WORKDIR.value:
        config.workdir = _WORKDIR.value
    try:
        pipeline.run(config)
    except UserInputError as e:
        if _show_tracebacks():
            raise
        _fail(str(e))


if __name__ == "__main__":
    app.run(main, flags_parser=_parse_flags)
