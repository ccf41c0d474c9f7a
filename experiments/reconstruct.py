"""The main job: the whole two-stage pipeline over one workdir.

  python experiments/reconstruct.py                      # synthetic room -> runs/synthetic_room/
  python experiments/reconstruct.py --config configs/synthetic_street.py
  python experiments/reconstruct.py --config configs/smoke.py --workdir /tmp/smoke \
      --config.train.steps=100 --config.pipeline.stop_after=stage1

Re-running the same command on the same workdir continues a killed run.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from panrecon_jax.allocator import reexec_with_fast_malloc  # noqa: E402

if __name__ == "__main__":
    reexec_with_fast_malloc()  # tcmalloc where present: 1.4x on the train step

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/synthetic_room.py", "Experiment config file (configs/*.py[:arg]).",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "", "Run folder (default runs/<config name>).")


def main(argv):
    del argv
    from panrecon_jax import pipeline

    config = _CONFIG.value
    if _WORKDIR.value:
        config.workdir = _WORKDIR.value
    pipeline.run(config)


if __name__ == "__main__":
    app.run(main)
