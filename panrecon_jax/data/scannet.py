"""ScanNet V2 scenes as exported by SensReader, with optional 2D ground-truth labels.

Scene folder layout (frame index i = 0, 1, ..., sorted numerically):
  color/{i}.jpg           RGB, 1296x968 (resized to the depth resolution on load)
  depth/{i}.png           uint16 millimetres, 0 = none, 640x480
  pose/{i}.txt            4x4 camera-to-world, OpenCV axes; rows of -inf mark lost tracking
                          (Scene drops those frames with a warning)
  intrinsic/intrinsic_depth.txt, intrinsic_color.txt   4x4 (K is the top-left 3x3)
  label-filt/{i}.png, instance-filt/{i}.png            optional: ScanNet label ids ('id'
                          column of scannetv2-labels.combined.tsv) and object ids (0 = none)
The tsv is looked for in the scene folder and the two folders above it.
"""

from __future__ import annotations

import csv
import warnings
from pathlib import Path

import numpy as np

from panrecon_jax.data import readers
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames, Scene

LABELS_TSV = "scannetv2-labels.combined.tsv"
# Spellings in the tsv's nyu40class column that differ from the plain English name.
NYU40_ALIASES = {"refridgerator": "refrigerator"}


def read_label_tsv(path: Path, classes: ClassRegistry) -> np.ndarray:
    """int [max id + 1]: our class id of each ScanNet label id, via its nyu40class name."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
    except OSError as e:
        raise FileNotFoundError(f"{path}: cannot read the ScanNet label table ({e})") from None
    if not rows or not {"id", "nyu40class"} <= set(rows[0]):
        raise ValueError(f"{path}: expected a tab-separated table with columns 'id' and "
                         f"'nyu40class' (scannetv2-labels.combined.tsv)")
    try:
        raw_ids = np.array([int(r["id"]) for r in rows])
    except (TypeError, ValueError):
        raise ValueError(f"{path}: column 'id' must hold integers") from None
    names = [NYU40_ALIASES.get((r["nyu40class"] or "").strip().lower(),
                               (r["nyu40class"] or "").strip()) for r in rows]
    table = np.zeros(raw_ids.max(initial=0) + 1, np.int64)
    table[raw_ids] = readers.ids_by_name(classes, names)
    return table


def _find_tsv(folder: Path) -> Path | None:
    for d in (folder, folder.parent, folder.parent.parent):
        if (d / LABELS_TSV).is_file():
            return d / LABELS_TSV
    return None


def _intrinsics(folder: Path, color_hw: tuple[int, int], depth_hw: tuple[int, int]) -> np.ndarray:
    """K [3, 3] at the depth resolution: the depth intrinsics, else the colour ones rescaled."""
    depth_k = folder / "intrinsic" / "intrinsic_depth.txt"
    if depth_k.is_file():
        return readers.read_matrix(depth_k, (4, 4), what="depth intrinsics (4x4)")[:3, :3]
    color_k = folder / "intrinsic" / "intrinsic_color.txt"
    if not color_k.is_file():
        raise FileNotFoundError(f"{folder / 'intrinsic'}: need intrinsic_depth.txt or "
                                f"intrinsic_color.txt (4x4)")
    K = readers.read_matrix(color_k, (4, 4), what="colour intrinsics (4x4)")[:3, :3]
    return readers.scale_intrinsics(K, color_hw, depth_hw)


def load_scannet(path: str | Path, scene: str = "", *, classes: ClassRegistry | None = None,
                 frame_stride: int = 1, max_frames: int = 0, depth_scale: float = 1000.0,
                 depth_max: float = 0.0) -> Scene:
    """ScanNet scene `path/scene` (or `path` itself when scene is '') as a lazy Scene."""
    folder = Path(path) / scene if scene else Path(path)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: ScanNet scene folder not found")
    files = {"color": readers.numbered_files(folder / "color", r"(\d+)\.(?:jpg|png)"),
             "depth": readers.numbered_files(folder / "depth", r"(\d+)\.png"),
             "pose": readers.numbered_files(folder / "pose", r"(\d+)\.txt")}
    if not files["depth"]:
        raise FileNotFoundError(f"{folder / 'depth'}: no {{i}}.png depth files")
    for kind, got in files.items():
        others = [i for i in files["depth"] if i not in got]
        extra = [i for i in got if i not in files["depth"]]
        if others or extra:
            raise ValueError(f"{folder}: frame counts differ: depth/ has {len(files['depth'])}, "
                             f"{kind}/ has {len(got)} (missing {kind} for frames {others[:10]}, "
                             f"{kind} without depth {extra[:10]})")
    ids = np.array(list(files["depth"]))
    ids = ids[readers.frame_indices(len(ids), stride=frame_stride, max_frames=max_frames)]
    depth_hw = readers.image_hw(files["depth"][ids[0]])
    color_hw = readers.image_hw(files["color"][ids[0]])
    K = _intrinsics(folder, color_hw, depth_hw)
    c2w = np.stack([readers.read_matrix(files["pose"][i], (4, 4), what="pose (4x4)") for i in ids])
    rgb = LazyFrames([files["color"][i] for i in ids], readers.ColorReader(*depth_hw),
                     (*depth_hw, 3), np.uint8)
    depth = LazyFrames([files["depth"][i] for i in ids],
                       readers.DepthPNGReader(depth_scale, depth_max), depth_hw, np.float32)

    semantic = instance = None
    if (folder / "label-filt").is_dir() or (folder / "instance-filt").is_dir():
        tsv = _find_tsv(folder)
        if tsv is None:
            warnings.warn(f"{folder}: label-filt/ found but no {LABELS_TSV} in the scene folder "
                          f"or above; labels are skipped", stacklevel=2)
        elif classes is None:
            warnings.warn(f"{folder}: labels are skipped (no class registry given)", stacklevel=2)
        else:
            sem_paths = [folder / "label-filt" / f"{i}.png" for i in ids]
            inst_paths = [folder / "instance-filt" / f"{i}.png" for i in ids]
            lacking = [str(p.relative_to(folder)) for p in sem_paths + inst_paths
                       if not p.is_file()]
            if lacking:
                raise FileNotFoundError(f"{folder}: {len(lacking)} label files missing for the "
                                        f"selected frames: {lacking[:10]}")
            semantic, instance = readers.label_stacks(
                sem_paths, inst_paths, read_label_tsv(tsv, classes), classes.thing_mask(),
                depth_hw)
    return Scene(rgb=rgb, depth=depth, K=K, c2w=c2w, names=[str(i) for i in ids],
                 classes=classes, semantic=semantic, instance=instance,
                 name=scene or folder.name, outdoor=False, source=str(folder))
