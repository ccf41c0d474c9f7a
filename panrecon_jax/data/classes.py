"""The class registry: names, prompt words, thing/stuff, colour (docs/conventions.md).

Semantic id 0 is unknown/void; classes are 1..C in registry order. Several prompt words
may map to one class ("sofa. couch"). Stuff classes have no instances.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Sequence

import numpy as np

# NYU40 colours as used by ScanNet's benchmark scripts (index 0 = void).
NYU40_PALETTE = np.array([
    (0, 0, 0), (174, 199, 232), (152, 223, 138), (31, 119, 180), (255, 187, 120),
    (188, 189, 34), (140, 86, 75), (255, 152, 150), (214, 39, 40), (197, 176, 213),
    (148, 103, 189), (196, 156, 148), (23, 190, 207), (178, 76, 76), (247, 182, 210),
    (66, 188, 102), (219, 219, 141), (140, 57, 197), (202, 185, 52), (51, 176, 203),
    (200, 54, 131), (92, 193, 61), (78, 71, 183), (172, 114, 82), (255, 127, 14),
    (91, 163, 138), (153, 98, 156), (140, 153, 101), (158, 218, 229), (100, 125, 154),
    (178, 127, 135), (120, 185, 128), (146, 111, 194), (44, 160, 44), (112, 128, 144),
    (96, 207, 209), (227, 119, 194), (213, 92, 176), (94, 106, 211), (82, 84, 163),
    (100, 85, 144),
], dtype=np.uint8)


def instance_palette(n: int, *, seed: int = 0) -> np.ndarray:
    """Distinct colours for ids 0..n-1 (0 = black): golden-ratio hues, shuffled saturations."""
    ids = np.arange(n)
    hue = (ids * 0.618033988749895 + 0.1 * seed) % 1.0
    sat = 0.55 + 0.45 * ((ids * 7) % 5) / 4.0
    val = 0.65 + 0.35 * ((ids * 3) % 4) / 3.0
    h6 = hue * 6.0
    c = val * sat
    x = c * (1 - np.abs(h6 % 2 - 1))
    m = val - c
    sector = np.floor(h6).astype(int) % 6
    zeros = np.zeros_like(c)
    table = np.stack([
        np.stack([c, x, zeros], -1), np.stack([x, c, zeros], -1), np.stack([zeros, c, x], -1),
        np.stack([zeros, x, c], -1), np.stack([x, zeros, c], -1), np.stack([c, zeros, x], -1),
    ], 0)
    rgb = table[sector, ids] + m[:, None]
    out = np.round(rgb * 255).astype(np.uint8)
    if n:
        out[0] = 0
    return out


@dataclasses.dataclass(frozen=True)
class ClassInfo:
    """One semantic class: its name, the prompt words that detect it, thing or stuff."""

    name: str
    prompts: tuple[str, ...]
    thing: bool
    color: tuple[int, int, int]


def _parse_spec(spec: str, index: int) -> ClassInfo:
    """One 'name|prompt. words|thing or stuff[|r,g,b]' entry; ValueError says what is wrong."""
    if not isinstance(spec, str):
        raise ValueError(f"expected a string 'name|prompt words|thing or stuff[|r,g,b]', got "
                         f"{type(spec).__name__}")
    parts = [p.strip() for p in spec.split("|")]
    if len(parts) not in (3, 4):
        raise ValueError(f"expected 3 or 4 '|'-separated fields 'name|prompt words|thing or "
                         f"stuff[|r,g,b]', got {len(parts)}")
    if parts[2] not in ("thing", "stuff"):
        raise ValueError(f"third field must be thing or stuff, got {parts[2]!r}")
    prompts = tuple(w.strip().lower() for w in parts[1].replace(",", ".").split(".") if w.strip())
    if not parts[0] or not prompts:
        raise ValueError("needs a class name and at least one prompt word")
    if len(parts) == 4:
        try:
            color = tuple(int(v) for v in parts[3].split(","))
        except ValueError:
            color = ()
        if len(color) != 3 or not all(0 <= v <= 255 for v in color):
            raise ValueError(f"colour must be three integers 'r,g,b' in 0..255, got {parts[3]!r}")
    else:
        color = tuple(int(v) for v in NYU40_PALETTE[1 + index % (len(NYU40_PALETTE) - 1)])
    return ClassInfo(parts[0], prompts, parts[2] == "thing", color)


@dataclasses.dataclass(frozen=True)
class ClassRegistry:
    """Ordered classes; semantic id of classes[i] is i + 1."""

    classes: tuple[ClassInfo, ...]

    def __post_init__(self):
        if not self.classes:
            raise ValueError("class registry is empty: give at least one class")
        names = [c.name for c in self.classes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"class registry has duplicate class names: {dup}")
        words = [w for c in self.classes for w in c.prompts]
        dupw = sorted({w for w in words if words.count(w) > 1})
        if dupw:
            raise ValueError(f"prompt words map to more than one class: {dupw}")
        for c in self.classes:
            if not c.name or not c.prompts or any(not w for w in c.prompts):
                raise ValueError(f"class {c.name!r} needs a name and non-empty prompt words")

    @classmethod
    def from_specs(cls, specs: Iterable[str] | str) -> "ClassRegistry":
        """Parse config specs 'name|prompt. words|thing|r,g,b' (colour optional: NYU40 order).

        Every malformed entry is named in one error (config.data.classes[i] and its text).
        """
        if isinstance(specs, str):
            raise ValueError(f"config.data.classes must be a list of 'name|prompt words|thing or "
                             f"stuff[|r,g,b]' strings, got the single string {specs!r}")
        out, bad = [], []
        for i, spec in enumerate(specs):
            try:
                out.append(_parse_spec(spec, i))
            except ValueError as e:
                bad.append(f"config.data.classes[{i}] {spec!r}: {e}")
        if bad:
            raise ValueError("\n".join(bad))
        if not out:
            raise ValueError("config.data.classes is empty: give at least one class "
                             "('name|prompt words|thing or stuff[|r,g,b]')")
        return cls(tuple(out))

    def to_specs(self) -> list[str]:
        return [f"{c.name}|{'. '.join(c.prompts)}|{'thing' if c.thing else 'stuff'}|"
                f"{','.join(str(v) for v in c.color)}" for c in self.classes]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    @property
    def num_classes(self) -> int:
        """C, not counting void."""
        return len(self.classes)

    def id_of(self, name: str) -> int:
        """Semantic id (1..C) of a class name; 0 when the class is not in the registry."""
        for i, c in enumerate(self.classes):
            if c.name == name:
                return i + 1
        return 0

    def class_of_prompt(self, word: str) -> int:
        """Semantic id of a detected phrase: exact prompt word, else a word contained in it."""
        w = word.strip().lower()
        for i, c in enumerate(self.classes):
            if w in c.prompts:
                return i + 1
        for i, c in enumerate(self.classes):
            if any(p in w for p in c.prompts):
                return i + 1
        return 0

    def thing_mask(self) -> np.ndarray:
        """bool [C + 1]: True where the semantic id is a thing class (void is False)."""
        return np.array([False] + [c.thing for c in self.classes])

    def colors(self) -> np.ndarray:
        """uint8 [C + 1, 3], index 0 = void (black)."""
        return np.array([(0, 0, 0)] + [c.color for c in self.classes], dtype=np.uint8)

    def remap_table(self, other: "ClassRegistry") -> np.ndarray:
        """int [len(other) + 1]: ids of `other` mapped to this registry by name (missing -> 0)."""
        return np.array([0] + [self.id_of(n) for n in other.names], dtype=np.int64)

    def prompt_text(self) -> str:
        """Grounding-DINO style caption: 'chair . table . sofa . couch .'."""
        return " . ".join(w for c in self.classes for w in c.prompts) + " ."

    def to_json(self) -> list[dict]:
        return [{"id": i + 1, "name": c.name, "prompts": list(c.prompts),
                 "thing": c.thing, "color": list(c.color)} for i, c in enumerate(self.classes)]

    @classmethod
    def from_json(cls, items: Sequence[dict]) -> "ClassRegistry":
        return cls(tuple(ClassInfo(d["name"], tuple(d["prompts"]), bool(d["thing"]),
                                   tuple(d["color"])) for d in items))
