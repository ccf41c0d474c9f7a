"""Masks from real tools converted into the `precomputed` format (perception/precomputed.py).

Formats read (README "Importing masks from other tools"):
  grounded_sam   one folder per frame (the demo's --output_dir): mask.json or label.json
                 [{"value": 1, "label": "chair", "logit": 0.45}, ...] (or "label": "chair(0.45)";
                 label.json may wrap the list as {"mask": [...]}), and either an id image
                 mask.png (pixel = "value") or one mask_<value>.png per object
  instance_pngs  <frame>_<k>_<class>_<score>.png per instance (nonzero = object), or a CSV
                 with columns file, frame, class, score (file relative to the CSV)
  coco           a COCO JSON: images (id, file_name, height, width), categories (id, name),
                 annotations (image_id, category_id, segmentation as RLE or polygons, score)
Class names map onto the prompt list by class name or prompt word (`resolve_class`);
unknown names are counted and reported, never dropped silently. Where masks overlap the
higher score wins, as the precomputed reader expects one id per pixel.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import re
import warnings
from pathlib import Path, PurePosixPath
from typing import Callable, Iterator

import cv2
import numpy as np
from skimage.draw import polygon2mask

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.readers import image_hw
from panrecon_jax.perception.precomputed import frame_paths, resolve_class
from panrecon_jax.workdir import read_image, read_json, write_json, write_png

FORMATS = ("grounded_sam", "instance_pngs", "coco")
_SCORED_LABEL = re.compile(r"^\s*(.*?)\s*\(\s*([-+0-9.eE]+)\s*\)\s*$")  # "chair(0.45)"
_SEQUENCE = re.compile(r"seq-\d+")


@dataclasses.dataclass(frozen=True)
class ToolMask:
    """One object as a tool reported it; `load` reads its bool [H, W] mask when needed."""

    label: str
    score: float
    load: Callable[[], np.ndarray]
    where: str  # the file (and entry) it came from, for error messages


@dataclasses.dataclass
class ToolFrame:
    """The masks a tool wrote for one image, under our frame name."""

    name: str
    masks: list[ToolMask]
    hw: tuple[int, int] | None = None  # (H, W) when the tool says it, else from the masks


@dataclasses.dataclass
class ImportSummary:
    """What an import wrote and what it could not map, for the user and import_summary.json."""

    frames: int = 0
    instances: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    unknown: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    hidden: int = 0  # masks left with no pixel after higher-scored masks took them

    def to_json(self) -> dict:
        return {"frames": self.frames, "instances_by_class": dict(self.instances),
                "unknown_labels": dict(self.unknown.most_common()),
                "hidden_by_overlap": self.hidden}

    def text(self) -> str:
        lines = [f"{self.frames} frames, {sum(self.instances.values())} masks written: "
                 + ", ".join(f"{k} {v}" for k, v in sorted(self.instances.items()))]
        if self.unknown:
            lines.append(f"{sum(self.unknown.values())} mask(s) with labels not in the prompt "
                         f"list left out: " + ", ".join(
                             f"{k!r} {v}" for k, v in self.unknown.most_common()))
        if self.hidden:
            lines.append(f"{self.hidden} mask(s) lost every pixel to higher-scored overlaps")
        return "\n".join(lines)


def frame_name_of(file_name: str) -> str:
    """Our frame name of an image path: its stem, 7-Scenes '.color' dropped, seq-XX_ kept."""
    p = PurePosixPath(str(file_name).replace("\\", "/"))
    stem = p.name[: -len(p.suffix)] if p.suffix else p.name
    stem = stem[: -len(".color")] if stem.endswith(".color") else stem
    parent = p.parent.name
    return f"{parent}_{stem}" if _SEQUENCE.fullmatch(parent) else stem


def parse_scored_label(text: str) -> tuple[str, float | None]:
    """('chair', 0.45) from 'chair(0.45)'; (text, None) when no score is attached."""
    m = _SCORED_LABEL.match(str(text))
    return (m.group(1), float(m.group(2))) if m else (str(text).strip(), None)


def _score(value, where: str) -> float:
    try:
        score = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: score must be a number in [0, 1], got {value!r}") from None
    if not np.isfinite(score) or not 0.0 <= score <= 1.0:
        raise ValueError(f"{where}: score must be in [0, 1], got {score}")
    return score


def _binary(path: Path) -> np.ndarray:
    """bool [H, W]: nonzero pixels of a mask image (any channel)."""
    img = read_image(path, unchanged=True)
    return (img.reshape(*img.shape[:2], -1) > 0).any(axis=-1)


# ---- readers: each yields ToolFrames --------------------------------------------------------
def _gsam_entries(path: Path) -> list[dict]:
    doc = read_json(path)
    items = doc.get("mask") if isinstance(doc, dict) else doc
    if not isinstance(items, list) or not all(isinstance(e, dict) for e in items):
        raise ValueError(f'{path}: expected [{{"value": 1, "label": "chair", "logit": 0.45}}, '
                         f'...] (or {{"mask": [...]}} as label.json)')
    return items


def _id_image(path: Path) -> np.ndarray:
    """int [H, W] ids of a single-channel (or grey RGB) id image."""
    img = read_image(path, unchanged=True)
    if img.ndim == 3 and img.shape[2] >= 3 and not (img[..., :1] == img[..., :3]).all():
        raise ValueError(f"{path}: a colour image, not an id image (the demo's mask.jpg is a "
                         f"matplotlib rendering); save the raw ids as a single-channel PNG "
                         f"(pixel = mask.json 'value') or one mask_<value>.png per object")
    ids = img[..., 0] if img.ndim == 3 else img
    if path.suffix.lower() in (".jpg", ".jpeg"):
        warnings.warn(f"{path}: JPEG id images are lossy; pixels whose value is not a listed "
                      f"'value' are left unlabelled (prefer PNG)", stacklevel=4)
    return ids.astype(np.int64)


def read_grounded_sam(folder: Path) -> Iterator[ToolFrame]:
    """Frames of Grounded-SAM demo outputs: one sub-folder per frame (or `folder` itself)."""
    folders = [folder] if _gsam_label_file(folder) else sorted(
        p for p in folder.iterdir() if p.is_dir() and _gsam_label_file(p))
    if not folders:
        raise FileNotFoundError(f"{folder}: no mask.json / label.json here or in its "
                                f"sub-folders (one sub-folder per frame, named like the frame)")
    for d in folders:
        label_file = _gsam_label_file(d)
        id_path = next((d / n for n in ("mask.png", "mask.tif", "mask.jpg") if (d / n).is_file()),
                       None)
        cache: dict = {}

        def ids(path=id_path, cache=cache):
            if "ids" not in cache:
                cache["ids"] = _id_image(path)
            return cache["ids"]

        masks = []
        for k, e in enumerate(_gsam_entries(label_file)):
            where = f"{label_file} entry {k}"
            if "value" not in e or "label" not in e:
                raise ValueError(f'{where}: needs "value" and "label", got {e!r}')
            label, score = parse_scored_label(e["label"])
            if int(e["value"]) == 0 or label.lower() == "background":
                continue
            score = e.get("logit", e.get("score", score))
            if score is None:
                raise ValueError(f'{where}: no score: give "logit" or the "label(0.45)" form')
            value = int(e["value"])
            own = d / f"mask_{value}.png"
            if own.is_file():
                load = (lambda p=own: _binary(p))
            elif id_path is not None:
                load = (lambda v=value, f=ids: f() == v)
            else:
                raise FileNotFoundError(f"{d}: no mask.png id image and no mask_{value}.png "
                                        f"for {label!r} (value {value})")
            masks.append(ToolMask(label, _score(score, where), load, where))
        yield ToolFrame(d.name, masks, image_hw(id_path) if id_path is not None else None)


def _gsam_label_file(d: Path) -> Path | None:
    return next((d / n for n in ("mask.json", "label.json") if (d / n).is_file()), None)


def parse_instance_png_name(name: str) -> tuple[str, int, str, float] | None:
    """(frame, k, class, score) of '<frame>_<k>_<class>_<score>.png'; None if it is not one.

    The frame name may hold '_' too: k is the last all-digit part before class and score.
    """
    if not name.lower().endswith(".png"):
        return None
    parts = name[:-4].split("_")
    if len(parts) < 4:
        return None
    try:
        score = float(parts[-1])
    except ValueError:
        return None
    for j in range(len(parts) - 3, 0, -1):
        if parts[j].isdigit():
            return "_".join(parts[:j]), int(parts[j]), " ".join(parts[j + 1:-1]), score
    return None


def read_instance_pngs(src: Path) -> Iterator[ToolFrame]:
    """Frames of per-instance mask PNGs: named '<frame>_<k>_<class>_<score>.png', or a CSV."""
    frames: dict[str, list[ToolMask]] = {}
    if src.suffix.lower() == ".csv":
        with open(src, newline="") as f:
            rows = list(csv.DictReader(f))
        need = {"file", "frame", "class", "score"}
        if not rows or not need <= set(rows[0]):
            raise ValueError(f"{src}: expected a CSV with columns {sorted(need)}")
        for lineno, r in enumerate(rows, 2):
            path = src.parent / r["file"]
            where = f"{src}:{lineno}"
            if not path.is_file():
                raise FileNotFoundError(f"{where}: mask file {path} not found")
            frames.setdefault(r["frame"], []).append(
                ToolMask(r["class"], _score(r["score"], where), lambda p=path: _binary(p), where))
    else:
        if not src.is_dir():
            raise FileNotFoundError(f"{src}: folder of <frame>_<k>_<class>_<score>.png masks "
                                    f"(or a .csv) not found")
        pngs = sorted(p for p in src.iterdir() if p.suffix.lower() == ".png")
        parsed = [(p, parse_instance_png_name(p.name)) for p in pngs]
        bad = [p.name for p, info in parsed if info is None]
        if bad or not pngs:
            raise ValueError(f"{src}: {len(bad)} PNGs are not named <frame>_<k>_<class>_"
                             f"<score>.png: {bad[:10]}" if bad else f"{src}: no PNG masks")
        for p, (frame, _, label, score) in parsed:
            frames.setdefault(frame, []).append(
                ToolMask(label, _score(score, str(p)), lambda p=p: _binary(p), str(p)))
    for name in sorted(frames):
        yield ToolFrame(name, frames[name])


def _decode_segmentation(seg, h: int, w: int, where: str) -> np.ndarray:
    """bool [h, w] of a COCO segmentation: RLE (compressed or not) or a list of polygons."""
    if isinstance(seg, list):
        polys = [np.asarray(p, np.float64).reshape(-1, 2) for p in seg if len(p) >= 6]
        if not polys:
            raise ValueError(f"{where}: polygon segmentation needs >= 3 points per polygon")
        # COCO coordinates put pixel (u, v)'s centre at (u + 0.5, v + 0.5). Pixels whose centre
        # is inside (skimage) match pycocotools on boxes; cv2.fillPoly adds the edge pixels.
        out = np.zeros((h, w), bool)
        for p in polys:
            out |= polygon2mask((h, w), p[:, ::-1] - 0.5)
        return out
    if not isinstance(seg, dict) or not {"size", "counts"} <= set(seg):
        raise ValueError(f"{where}: segmentation must be RLE {{size, counts}} or polygons")
    try:
        from pycocotools import mask as mask_utils
    except ImportError:
        raise ImportError(f"{where}: RLE masks need pycocotools: pip install "
                          f"'panrecon_jax[import]' (or pip install pycocotools)") from None
    rle = seg
    if isinstance(seg["counts"], list):
        rle = mask_utils.frPyObjects(seg, *seg["size"])
    m = mask_utils.decode(rle).astype(bool)
    if m.shape != (h, w):
        raise ValueError(f"{where}: RLE size {list(m.shape)} differs from the image's {h}x{w}")
    return m


def read_coco(path: Path) -> Iterator[ToolFrame]:
    """Frames of a COCO-style JSON (images, categories, annotations with masks and scores)."""
    doc = read_json(path)
    if not isinstance(doc, dict) or not {"images", "annotations", "categories"} <= set(doc):
        raise ValueError(f"{path}: expected a COCO JSON with 'images', 'annotations' and "
                         f"'categories' (a results list alone names no images: merge it with "
                         f"the dataset's 'images' and 'categories')")
    cats = {c["id"]: c["name"] for c in doc["categories"]}
    images = {im["id"]: im for im in doc["images"]}
    per_image: dict = {i: [] for i in images}
    unscored = 0
    for k, a in enumerate(doc["annotations"]):
        where = f"{path} annotation {k} (id {a.get('id')})"
        if a.get("image_id") not in images or a.get("category_id") not in cats:
            raise ValueError(f"{where}: image_id {a.get('image_id')!r} or category_id "
                             f"{a.get('category_id')!r} is not listed in images / categories")
        if "score" not in a:
            unscored += 1
        im = images[a["image_id"]]
        h, w = int(im["height"]), int(im["width"])
        per_image[a["image_id"]].append(ToolMask(
            cats[a["category_id"]], _score(a.get("score", 1.0), where),
            lambda s=a.get("segmentation"), h=h, w=w, where=where:
                _decode_segmentation(s, h, w, where), where))
    if unscored:
        warnings.warn(f"{path}: {unscored} annotations have no 'score' (ground-truth style); "
                      f"score 1.0 is used, so their overlaps are resolved by file order",
                      stacklevel=3)
    for i, im in images.items():
        yield ToolFrame(frame_name_of(im["file_name"]), per_image[i],
                        (int(im["height"]), int(im["width"])))


READERS = {"grounded_sam": read_grounded_sam, "instance_pngs": read_instance_pngs,
           "coco": read_coco}


# ---- writing --------------------------------------------------------------------------------
def compose(frame: ToolFrame, registry: ClassRegistry, summary: ImportSummary,
            size_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, list[dict]]:
    """(instance uint16 [H, W], JSON items) of one frame: known classes, higher score on top."""
    known = []
    for m in frame.masks:
        cid = resolve_class(registry, m.label)
        if cid:
            known.append((m, cid))
        else:
            summary.unknown[m.label] += 1
    hw = frame.hw
    masks = []
    for m, _ in known:
        mask = np.asarray(m.load(), bool)
        if hw is not None and mask.shape != tuple(hw):
            raise ValueError(f"{m.where}: mask is {mask.shape[1]}x{mask.shape[0]} (WxH), other "
                             f"masks of frame {frame.name!r} are {hw[1]}x{hw[0]}")
        hw = mask.shape
        masks.append(mask)
    if hw is None and frame.masks:  # only unknown labels: the size from any of its masks
        hw = np.shape(frame.masks[0].load())
    if hw is None:
        raise ValueError(f"frame {frame.name!r}: no masks and no image size; cannot write "
                         f"its (empty) instance map")
    owner = np.full(hw, -1, np.int64)
    for k in sorted(range(len(known)), key=lambda k: known[k][0].score):  # low first: high wins
        owner[masks[k]] = k
    if size_hw is not None and tuple(size_hw) != tuple(hw):
        owner = cv2.resize(owner.astype(np.int32), (size_hw[1], size_hw[0]),
                           interpolation=cv2.INTER_NEAREST).astype(np.int64)
    instance = np.zeros(owner.shape, np.uint16)
    items = []
    for k in sorted(range(len(known)), key=lambda k: -known[k][0].score):
        pixels = owner == k
        if not pixels.any():
            summary.hidden += 1
            continue
        m, cid = known[k]
        instance[pixels] = len(items) + 1
        items.append({"id": len(items) + 1, "class": registry.names[cid - 1],
                      "score": round(m.score, 6), "label": m.label})
        summary.instances[registry.names[cid - 1]] += 1
    return instance, items


def import_masks(fmt: str, src: str | Path, out: str | Path, registry: ClassRegistry, *,
                 strict: bool = False, size_hw: tuple[int, int] | None = None) -> ImportSummary:
    """Convert `src` (in format `fmt`) into the precomputed format under `out`; see module doc.

    strict: refuse (write nothing) when any label is not a class or prompt word.
    size_hw: resize every id map to (H, W) (nearest), e.g. to the scene's depth resolution.
    """
    if fmt not in READERS:
        raise ValueError(f"--format {fmt!r}: expected one of {list(FORMATS)}")
    src, out = Path(src), Path(out)
    if not src.exists():
        raise FileNotFoundError(f"{src}: input not found")
    frames = list(READERS[fmt](src))
    names = [f.name for f in frames]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{src}: several inputs map to the same frame names {dup[:10]}")
    unknown = collections.Counter(m.label for f in frames for m in f.masks
                                  if not resolve_class(registry, m.label))
    if strict and unknown:
        raise ValueError(f"{src}: labels not in the prompt list {registry.names} (nor their "
                         f"prompt words): " + ", ".join(f"{k!r} x{v}" for k, v in
                                                        unknown.most_common()))
    summary = ImportSummary()
    for frame in frames:
        instance, items = compose(frame, registry, summary, size_hw)
        paths = frame_paths(out, frame.name)
        write_png(paths["instance"], instance)
        write_json(paths["json"], {"instances": items})  # last: marks the frame complete
        summary.frames += 1
    write_json(out / "import_summary.json", summary.to_json())
    return summary
