"""Material families for the synthetic scenes: appearance that goes with the class.

A family (wood, fabric, metal, ...) is a colour distribution in HSV (hue, saturation and
value ranges; hue in turns) with a procedural texture kind and a texture-scale range; its
second colour is the first darkened by `contrast` (grain, weave, mortar). A class maps to one
or several families with probabilities (chairs are wood, fabric or plastic; sofas fabric or
leather), so look-alike classes share families and no class is one flat colour. Each
instance draws its own colour and scale (`draw`), or a set shares one look with a small
per-instance variation (`variant`), like a matching set of chairs.
"""

from __future__ import annotations

import colorsys
import dataclasses

import numpy as np

from panrecon_jax.data import primitives as prim
from panrecon_jax.data.layout import Look


@dataclasses.dataclass(frozen=True)
class Family:
    """A material's colour distribution (HSV ranges, hue in turns) and texture."""

    texture: int
    hue: tuple[float, float]
    sat: tuple[float, float]
    val: tuple[float, float]
    scale: tuple[float, float]  # metres per texture cell
    contrast: float = 0.8  # value of colour b relative to colour a


FAMILIES = {
    # furniture and room shell
    "wood": Family(prim.STRIPES, (0.05, 0.11), (0.35, 0.7), (0.3, 0.8), (0.02, 0.06), 0.8),
    "fabric": Family(prim.NOISE, (0.0, 1.0), (0.15, 0.6), (0.25, 0.8), (0.03, 0.08), 0.75),
    "plastic": Family(prim.SOLID, (0.0, 1.0), (0.0, 0.8), (0.3, 0.95), (1.0, 1.0), 1.0),
    "metal": Family(prim.NOISE, (0.55, 0.65), (0.0, 0.1), (0.25, 0.7), (0.05, 0.15), 0.9),
    "leather": Family(prim.NOISE, (0.02, 0.1), (0.3, 0.75), (0.12, 0.55), (0.02, 0.05), 0.8),
    "painted": Family(prim.SOLID, (0.0, 1.0), (0.0, 0.35), (0.55, 0.95), (1.0, 1.0), 1.0),
    "painted_wall": Family(prim.NOISE, (0.05, 0.6), (0.02, 0.2), (0.7, 0.93), (0.2, 0.4), 0.9),
    "plaster": Family(prim.NOISE, (0.08, 0.14), (0.0, 0.08), (0.85, 0.97), (0.3, 0.5), 0.92),
    "tile": Family(prim.CHECKER, (0.0, 1.0), (0.0, 0.2), (0.4, 0.9), (0.3, 0.6), 0.8),
    "floorboards": Family(prim.STRIPES, (0.05, 0.1), (0.3, 0.6), (0.3, 0.7), (0.12, 0.2), 0.8),
    "carpet": Family(prim.NOISE, (0.0, 1.0), (0.05, 0.4), (0.3, 0.65), (0.05, 0.1), 0.85),
    "ceramic": Family(prim.STRIPES, (0.0, 0.12), (0.3, 0.7), (0.4, 0.85), (0.04, 0.08), 0.85),
    "cardboard": Family(prim.NOISE, (0.07, 0.1), (0.4, 0.6), (0.5, 0.75), (0.04, 0.08), 0.8),
    "leaves": Family(prim.NOISE, (0.22, 0.36), (0.45, 0.8), (0.3, 0.65), (0.04, 0.08), 0.6),
    "paper": Family(prim.NOISE, (0.1, 0.16), (0.1, 0.45), (0.85, 0.98), (0.02, 0.05), 0.9),
    "linen": Family(prim.CHECKER, (0.0, 1.0), (0.0, 0.35), (0.7, 0.97), (0.1, 0.25), 0.85),
    # street
    "asphalt": Family(prim.NOISE, (0.6, 0.7), (0.0, 0.08), (0.28, 0.42), (0.3, 0.5), 0.85),
    "concrete": Family(prim.CHECKER, (0.08, 0.14), (0.02, 0.1), (0.55, 0.72), (0.5, 0.8), 0.88),
    "brick": Family(prim.CHECKER, (0.0, 0.06), (0.45, 0.7), (0.35, 0.65), (0.2, 0.35), 0.7),
    "facade": Family(prim.STRIPES, (0.0, 1.0), (0.05, 0.35), (0.5, 0.9), (0.8, 2.0), 0.55),
    "glass": Family(prim.STRIPES, (0.52, 0.62), (0.2, 0.4), (0.12, 0.3), (0.2, 0.35), 0.6),
    "car_paint": Family(prim.SOLID, (0.0, 1.0), (0.0, 0.85), (0.15, 0.9), (1.0, 1.0), 1.0),
    "rubber": Family(prim.SOLID, (0.0, 1.0), (0.0, 0.05), (0.05, 0.12), (1.0, 1.0), 1.0),
    "clothing": Family(prim.STRIPES, (0.0, 1.0), (0.1, 0.8), (0.15, 0.85), (0.05, 0.12), 0.6),
    "skin": Family(prim.SOLID, (0.04, 0.09), (0.25, 0.6), (0.3, 0.9), (1.0, 1.0), 1.0),
    "foliage": Family(prim.NOISE, (0.2, 0.33), (0.45, 0.8), (0.25, 0.6), (0.2, 0.4), 0.6),
    "grass": Family(prim.NOISE, (0.2, 0.3), (0.4, 0.7), (0.35, 0.6), (0.5, 1.0), 0.75),
    "bark": Family(prim.STRIPES, (0.06, 0.1), (0.3, 0.55), (0.2, 0.4), (0.08, 0.12), 0.8),
}

# class (or part role) -> ((family, probability), ...)
CLASS_MATERIALS = {
    "chair": (("wood", 0.45), ("fabric", 0.35), ("plastic", 0.2)),
    "sofa": (("fabric", 0.65), ("leather", 0.35)),
    "table": (("wood", 0.7), ("painted", 0.3)),
    "cabinet": (("wood", 0.55), ("painted", 0.45)),
    "bed": (("wood", 0.6), ("painted", 0.4)),
    "bedding": (("linen", 0.6), ("fabric", 0.4)),
    "box": (("cardboard", 0.7), ("painted", 0.3)),
    "lampshade": (("paper", 0.6), ("fabric", 0.4)),
    "pot": (("ceramic", 0.7), ("plastic", 0.3)),
    "plant": (("leaves", 1.0),),
    "frame": (("metal", 0.6), ("wood", 0.4)),  # chair legs, lamp poles, handles
    "wall": (("painted_wall", 0.7), ("plaster", 0.3)),
    "floor": (("floorboards", 0.5), ("tile", 0.3), ("carpet", 0.2)),
    "ceiling": (("plaster", 1.0),),
    "road": (("asphalt", 1.0),),
    "sidewalk": (("concrete", 0.7), ("brick", 0.3)),
    "building": (("facade", 0.65), ("brick", 0.35)),
    "car": (("car_paint", 1.0),),
    "pole": (("metal", 1.0),),
    "person": (("clothing", 1.0),),
    "skin": (("skin", 1.0),),
    "bicycle": (("metal", 0.5), ("car_paint", 0.5)),
    "tyre": (("rubber", 1.0),),
    "window": (("glass", 1.0),),
    "hedge": (("foliage", 1.0),),
    "tree": (("foliage", 1.0),),
    "bark": (("bark", 1.0),),
    "grass": (("grass", 1.0),),
}


def family_of(rng: np.random.Generator, role: str) -> str:
    """One family name for a class / part role, drawn by CLASS_MATERIALS' probabilities."""
    if role not in CLASS_MATERIALS:
        raise ValueError(f"materials: no families for {role!r}; known: {sorted(CLASS_MATERIALS)}")
    names, p = zip(*CLASS_MATERIALS[role])
    return names[int(rng.choice(len(names), p=np.asarray(p) / np.sum(p)))]


def _rgb(h: float, s: float, v: float) -> tuple:
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, np.clip(s, 0, 1), np.clip(v, 0, 1)))


def draw(rng: np.random.Generator, family: str) -> Look:
    """A fresh Look from `family`: colour and texture scale drawn from its ranges."""
    f = FAMILIES[family]
    h, s, v = (float(rng.uniform(*r)) for r in (f.hue, f.sat, f.val))
    # colour b: darker (grain, weave), hue shifted a little
    b = _rgb(h + rng.uniform(-0.02, 0.02), s * rng.uniform(0.9, 1.1), v * f.contrast)
    return Look(f.texture, _rgb(h, s, v), b, float(rng.uniform(*f.scale)),
                int(rng.integers(1 << 30)))


def for_class(rng: np.random.Generator, role: str) -> Look:
    """A Look for one instance of `role`: its family drawn, then its colour and scale."""
    return draw(rng, family_of(rng, role))


def variant(rng: np.random.Generator, look: Look, *, hue=0.015, value=0.06) -> Look:
    """The same material with a small hue / brightness jitter and a new noise seed."""
    dh, dv = rng.uniform(-hue, hue), rng.uniform(1 - value, 1 + value)

    def shift(c):
        h, s, v = colorsys.rgb_to_hsv(*c)
        return _rgb(h + dh, s, v * dv)

    return Look(look.texture, shift(look.color_a), shift(look.color_b),
                look.scale * float(rng.uniform(0.9, 1.1)), int(rng.integers(1 << 30)))
