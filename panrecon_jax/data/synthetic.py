"""Procedural scenes with ground truth: the entry point every user runs first (DESIGN 9).

`make_synthetic_scene(config)` reads config.data.source ("synthetic_room" |
"synthetic_street"), config.data.synthetic.* and config.seed, and returns a `Scene` with
rgb, z-depth, OpenCV c2w poses, K, GT semantic / instance maps (uint16, instance ids global
and stable across frames, stuff = 0) and the labelled GT mesh (world metres, vertex
attributes 'semantic' and 'instance'). Deterministic from the seed.
"""

from __future__ import annotations

from panrecon_jax.data.scene import Scene
from panrecon_jax.data.synthetic_room import ROOM_CLASSES, make_room

SOURCES = ("synthetic_room", "synthetic_street")

__all__ = ["ROOM_CLASSES", "SOURCES", "make_room", "make_synthetic_scene"]


def make_synthetic_scene(config) -> Scene:
    """The synthetic Scene named by config.data.source, from config.seed."""
    source = str(config.data.source)
    if source == "synthetic_room":
        return make_room(config.data.synthetic, seed=int(config.seed))
    if source == "synthetic_street":
        raise NotImplementedError("data.source='synthetic_street' is not available yet")
    raise ValueError(f"data.source={source!r} is not a synthetic scene; expected one of {SOURCES}")
