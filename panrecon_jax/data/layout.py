"""Placing labelled, textured parts: objects built in their own frame, numbered instances.

An object frame has x right, y = the way the object faces, z up; `pose` = (x, y, yaw) puts
it on the world ground plane (z up). Thing objects get instance ids 1, 2, ... in creation
order; stuff gets instance 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from panrecon_jax.data import primitives as prim
from panrecon_jax.data.classes import ClassRegistry


@dataclasses.dataclass(frozen=True)
class Look:
    """A procedural appearance shared by all parts of one object (or by look-alike objects)."""

    texture: int
    color_a: tuple
    color_b: tuple
    scale: float
    seed: int = 0


class Builder:
    """Collects parts, placing object-frame shapes by (x, y, yaw) and numbering instances."""

    def __init__(self, classes: ClassRegistry, rng: np.random.Generator):
        self.classes, self.rng, self.parts, self.next_instance = classes, rng, [], 1

    def look(self, texture, a, b, scale, *, jitter=0.04) -> Look:
        j = lambda c: tuple(np.clip(np.asarray(c) + self.rng.uniform(-jitter, jitter, 3),  # noqa
                                    0, 1))
        return Look(texture, j(a), j(b), scale, int(self.rng.integers(1 << 30)))

    def new_object(self, name: str) -> tuple[int, int]:
        sem = self.classes.id_of(name)
        if sem == 0:
            raise ValueError(f"scene generator: class {name!r} is not in its class list "
                             f"{self.classes.names}")
        if self.classes.classes[sem - 1].thing:
            self.next_instance += 1
            return sem, self.next_instance - 1
        return sem, 0

    def mark(self) -> tuple[int, int]:
        """A point to `rollback` to: (number of parts, next instance id)."""
        return len(self.parts), self.next_instance

    def rollback(self, mark: tuple[int, int]) -> None:
        """Forget the parts and instance ids made since `mark` (a placement that did not fit)."""
        del self.parts[mark[0]:]
        self.next_instance = mark[1]

    def shift(self, start: int, dx: float, dy: float) -> None:
        """Move the parts made since index `start` by (dx, dy) metres on the ground."""
        self.parts[start:] = [dataclasses.replace(
            p, center=(p.center[0] + dx, p.center[1] + dy, p.center[2]))
            for p in self.parts[start:]]

    def add(self, kind, center, size, look: Look, labels, *, pose=(0.0, 0.0, 0.0), R=None):
        x, y, yaw = pose
        Ry = prim.yaw_matrix(yaw)
        self.parts.append(prim.Part(
            kind=kind, center=tuple(np.array([x, y, 0.0]) + Ry @ np.asarray(center, float)),
            size=tuple(size), R=Ry @ (np.eye(3) if R is None else R), semantic=labels[0],
            instance=labels[1], texture=look.texture, color_a=look.color_a,
            color_b=look.color_b, tex_scale=look.scale, tex_seed=look.seed))


def compose(group_yaw: float, x: float, y: float, yaw: float = 0.0) -> tuple:
    """World pose (x, y, yaw) of a member at (x, y, yaw) in a group frame at the origin."""
    c, s = np.cos(group_yaw), np.sin(group_yaw)
    return (c * x - s * y, s * x + c * y, group_yaw + yaw)
