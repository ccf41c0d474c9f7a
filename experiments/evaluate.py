"""Re-evaluate an existing run: python experiments/evaluate.py --workdir runs/synthetic_room.

Writes eval/metrics.json, eval/report.md and figures again (e.g. with --protocol=authors
or --render=volume).
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import app, flags  # noqa: E402

_WORKDIR = flags.DEFINE_string("workdir", None, "Run folder written by reconstruct.py.",
                               required=True)
_PROTOCOL = flags.DEFINE_enum("protocol", None, ["panoptic_lifting", "authors"],
                              "PQ^s protocol (default: the run's config).")
_RENDER = flags.DEFINE_enum("render", None, ["surface", "volume"],
                            "How test views are rendered (default: the run's config).")


def main(argv):
    del argv
    from panrecon_jax import pipeline

    metrics = pipeline.evaluate(_WORKDIR.value, protocol=_PROTOCOL.value,
                                 render=_RENDER.value)
    print(json.dumps(metrics, indent=2))


if __name__ == "__main__":
    app.run(main)
