"""The label-propagation check (issue 6) at a larger size than its test, on a CPU in minutes.

Run:  python experiments/label_propagation.py --config configs/label_propagation.py [--json]

The synthetic room, 48 frames of 160x120; chairs unknown in every frame in the east half of
the room. Field, sampling and batch as configs/smoke.py except the semantic head (base: 128
hidden); stage 1, then stage 2 from it, for the base config's step counts (330, 380).
Features: the perception stage's backend (base: the pixel-only stand-in); the experiment
scales the stand-in's DINOv2 patch to the frame (7 px here), so the feature grid is the base
320x240 frames' one. Measured numbers: experiments/label_propagation.py.
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402
import smoke  # noqa: E402


def get_config():
    c = smoke.get_config()
    c.name = "label_propagation"
    c.data.synthetic.num_frames = 48
    c.data.synthetic.height = 120
    c.data.synthetic.width = 160
    b = base.get_config()
    c.field.semantic_hidden = b.field.semantic_hidden
    c.train.stage1_steps = b.train.stage1_steps
    c.train.stage2_steps = b.train.stage2_steps
    c.train.stage2_init = "stage1"
    c.train.stage2_frozen = False  # the propagation figures were measured with stage 2's geometry trained
    c.train.log_every = 50
    c.train.ckpt_every = 500
    return c
