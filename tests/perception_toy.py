"""A hand-made labelled scene for the perception tests: rectangles that pan across frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from panrecon_jax.config import load_config
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene
from panrecon_jax.perception import stage as perception_stage

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def toy_config(overrides: dict | None = None):
    return load_config(str(CONFIGS / "smoke.py"), overrides)


def gt_registry(config) -> ClassRegistry:
    """The room prompt classes plus 'window', which is not prompted."""
    return ClassRegistry.from_specs(list(config.data.classes) + ["window|window|stuff"])


# (class name, instance id, x0, y0, x1, y1) in units of a 160 x 120 frame
OBJECTS = (
    ("window", 0, 20, 10, 60, 40),
    ("chair", 1, 10, 70, 35, 105),
    ("chair", 2, 35, 72, 58, 104),  # touches chair 1: under-segmentation candidate
    ("table", 3, 70, 60, 120, 95),
    ("sofa", 4, 120, 55, 175, 100),  # cut by the right border in most frames
    ("lamp", 5, 95, 20, 103, 45),
    ("box", 6, 62, 100, 72, 110),
    ("plant", 7, 140, 20, 152, 50),
    ("cabinet", 8, 75, 15, 90, 50),
)


def toy_scene(config, *, num_frames: int = 6, hw: tuple[int, int] = (120, 160)) -> Scene:
    """Wall above, floor below, OBJECTS on top, panning 3 px per frame to the left."""
    h, w = hw
    reg = gt_registry(config)
    sy, sx = h / 120.0, w / 160.0
    sem = np.zeros((num_frames, h, w), np.uint16)
    inst = np.zeros((num_frames, h, w), np.uint16)
    ys, xs = np.mgrid[0:h, 0:w]
    for f in range(num_frames):
        shift = 3 * f * sx
        sem[f] = np.where(ys < 0.55 * h, reg.id_of("wall"), reg.id_of("floor"))
        for name, iid, x0, y0, x1, y1 in OBJECTS:
            m = ((xs >= x0 * sx - shift) & (xs < x1 * sx - shift)
                 & (ys >= y0 * sy) & (ys < y1 * sy))
            sem[f][m] = reg.id_of(name)
            inst[f][m] = iid
        sem[f][:2] = 0  # a void strip (GT unlabelled)
    rng = np.random.default_rng(0)
    rgb = (reg.colors()[sem].astype(np.int64) + rng.integers(-10, 10, (num_frames, h, w, 3)))
    c2w = np.tile(np.eye(4), (num_frames, 1, 1))
    c2w[:, 0, 3] = np.arange(num_frames) * 0.05
    K = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1.0]])
    return Scene(rgb=np.clip(rgb, 0, 255).astype(np.uint8),
                 depth=np.full((num_frames, h, w), 2.0, np.float32), K=K, c2w=c2w,
                 names=[f"frame{f:03d}" for f in range(num_frames)], classes=reg,
                 semantic=sem, instance=inst, name="toy")


_MAKE_MASK_MODEL = perception_stage.make_mask_model  # the real factory, before tests patch it


def count_mask_calls(monkeypatch, calls: list, fail_at: int | None = None) -> None:
    """Make the perception stage's mask model record the frames it computes in `calls` (and
    stop at frame `fail_at` as a kill would), wrapping the real factory."""
    def make(scene, config):
        model = _MAKE_MASK_MODEL(scene, config)

        def run(rgb, index, name):
            if index == fail_at:
                raise KeyboardInterrupt("killed")
            calls.append(index)
            return model(rgb, index, name)
        return run

    monkeypatch.setattr(perception_stage, "make_mask_model", make)
