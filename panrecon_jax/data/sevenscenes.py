"""7-Scenes / 3DMatch layout: loader and writer (so a synthetic scene round-trips through disk).

Layout of a scene folder (flat, as `save_sevenscenes` writes it), or of each `seq-XX/`
sub-folder of a scene as 3DMatch / 7-Scenes publish it (frames named `seq-XX_frame-XXXXXX`):
  camera-intrinsics.txt        3x3 K of the depth camera (one for all frames); looked for in
                               the sequence folder, then the scene folder; 7-Scenes ships none,
                               so its published Kinect K (585, 585, 320, 240) is used, warned
  frame-XXXXXX.color.jpg|png   RGB (resized to the depth resolution on load; K is the depth K)
  frame-XXXXXX.depth.png       uint16 depth, `depth_scale` units per metre (mm); 0 and 65535 = none
  frame-XXXXXX.pose.txt        4x4 camera-to-world, OpenCV axes, metres
Our extension for ground truth (all optional):
  frame-XXXXXX.semantic.png / frame-XXXXXX.instance.png   uint16 labels (ids of classes.json)
  classes.json                 ClassRegistry.to_json() of those ids
  gt_mesh.ply                  mesh with uint16 vertex properties `semantic` and `instance`
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import trimesh

from panrecon_jax.data import readers
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames, Scene
from panrecon_jax.errors import UserInputError
from panrecon_jax.workdir import read_json, write_bytes, write_json, write_png

INVALID_DEPTH = 65535  # 7-Scenes marks missing Kinect depth with 65535 as well as 0
# 7-Scenes ships no intrinsics file; these are its published Kinect depth intrinsics.
KINECT_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SEQUENCE = re.compile(r"seq-\d+")


def _frame_name(i: int) -> str:
    return f"frame-{i:06d}"


def _color_path(folder: Path, i: int) -> Path | None:
    for ext in (".color.png", ".color.jpg"):
        p = folder / f"{_frame_name(i)}{ext}"
        if p.is_file():
            return p
    return None


def _missing(kind: str, names: list[str]) -> str:
    more = " ..." if len(names) > 10 else ""
    return f"{len(names)} frames lack a {kind} file: {names[:10]}{more}"


def _read_label_mesh(path: Path, table: np.ndarray, thing: np.ndarray):
    """The GT mesh with vertex_attributes 'semantic' / 'instance' mapped to our class ids."""
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for a broken file
        raise ValueError(f"{path}: not a readable PLY mesh ({e})") from None
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    fields = raw.dtype.names if raw is not None and raw.dtype.names else ()
    missing = [k for k in ("semantic", "instance") if k not in fields]
    if missing:
        raise ValueError(f"{path}: GT mesh needs vertex properties 'semantic' and 'instance', "
                         f"missing {missing} (has {list(fields)})")
    sem = readers.lookup(table, np.asarray(raw["semantic"]).reshape(-1)).astype(np.uint16)
    inst = np.where(thing[sem], np.asarray(raw["instance"]).reshape(-1), 0).astype(np.uint16)
    mesh.vertex_attributes["semantic"] = sem
    mesh.vertex_attributes["instance"] = inst
    return mesh


def _frame_folders(folder: Path) -> list[tuple[Path, str]]:
    """(folder of frame files, name prefix): the folder itself, or each of its seq-XX/."""
    if any(folder.glob("frame-*.depth.png")):
        return [(folder, "")]
    seqs = sorted(p for p in folder.iterdir() if p.is_dir() and SEQUENCE.fullmatch(p.name))
    if not seqs:
        raise FileNotFoundError(f"{folder}: no frame-XXXXXX.depth.png files and no seq-XX/ "
                                f"sub-folders holding them")
    return [(s, f"{s.name}_") for s in seqs]


def _find_up(folder: Path, frames: Path, file: str) -> Path | None:
    """`file` in the frames folder, the folder pointed at, or (for a sequence) one level up."""
    up = (frames.parent,) if SEQUENCE.fullmatch(frames.name) else ()
    for d in dict.fromkeys((frames, folder, *up)):
        if (d / file).is_file():
            return d / file
    return None


def _intrinsics(folder: Path, frames: Path, warned: list[Path]) -> np.ndarray:
    """K [3, 3] from camera-intrinsics.txt (3DMatch), else the 7-Scenes Kinect default."""
    path = _find_up(folder, frames, "camera-intrinsics.txt")
    if path is not None:
        return readers.read_matrix(path, (3, 3), what="intrinsics (3x3)")
    if not warned:
        warnings.warn(f"{frames}: no camera-intrinsics.txt here or one level up; using the "
                      f"published 7-Scenes Kinect intrinsics fx = fy = 585, cx = 320, cy = 240 "
                      f"(set data.intrinsics = (fx, fy, cx, cy) if your camera differs)",
                      stacklevel=3)
    warned.append(frames)
    return KINECT_K.copy()


def load_sevenscenes(folder: str | Path, *, classes: ClassRegistry | None = None,
                     frame_stride: int = 1, max_frames: int = 0, depth_scale: float = 1000.0,
                     depth_max: float = 0.0, intrinsics: Sequence[float] = (),
                     name: str | None = None) -> Scene:
    """A 7-Scenes / 3DMatch scene or sequence folder as a lazy Scene (see module docstring).

    A folder of seq-XX/ sub-folders loads every sequence, frames named `seq-XX_frame-XXXXXX`.
    `intrinsics` = (fx, fy, cx, cy) replaces camera-intrinsics.txt. Labels are mapped onto
    `classes` by class name; without `classes` the folder's classes.json is the registry.
    Labels without a classes.json are skipped with a warning (their ids would mean nothing).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: 7-Scenes folder not found")
    given_K = (readers.intrinsics_matrix(intrinsics, what="config.data.intrinsics")
               if len(intrinsics) else None)
    entries, seq_K, warned = [], {}, []  # entries: (frames folder, frame number, name)
    for frames, prefix in _frame_folders(folder):
        depth_files = readers.numbered_files(frames, r"frame-(\d+)\.depth\.png")
        if not depth_files:
            raise FileNotFoundError(f"{frames}: no frame-XXXXXX.depth.png files")
        seq_K[frames] = given_K if given_K is not None else _intrinsics(folder, frames, warned)
        entries += [(frames, i, prefix + _frame_name(i)) for i in depth_files]
    entries = [entries[k] for k in readers.frame_indices(len(entries), stride=frame_stride,
                                                         max_frames=max_frames)]
    names = [n for _, _, n in entries]
    stems = [frames / _frame_name(i) for frames, i, _ in entries]
    color = [_color_path(frames, i) for frames, i, _ in entries]
    problems = [f"{folder}: " + _missing("frame-XXXXXX.color.jpg/.png",
                                         [n for n, c in zip(names, color) if c is None])
                ] if any(c is None for c in color) else []
    problems += readers.files_without_depth([f for f, _ in _frame_folders(folder)])
    try:
        c2w = readers.read_matrices([Path(f"{s}.pose.txt") for s in stems], (4, 4),
                                    what="pose (4x4)")
    except UserInputError as e:
        problems += e.problems
    if problems:
        raise UserInputError(problems)
    K = np.stack([seq_K[frames] for frames, _, _ in entries])
    hw = readers.image_hw(Path(f"{stems[0]}.depth.png"))
    rgb = LazyFrames(color, readers.ColorReader(*hw), (*hw, 3), np.uint8)
    depth = LazyFrames([f"{s}.depth.png" for s in stems],
                       readers.DepthPNGReader(depth_scale, depth_max, INVALID_DEPTH), hw,
                       np.float32)

    semantic = instance = gt_mesh = None
    sem_paths = [Path(f"{s}.semantic.png") for s in stems]
    inst_paths = [Path(f"{s}.instance.png") for s in stems]
    have = [p.is_file() for p in sem_paths] + [p.is_file() for p in inst_paths]
    registry = classes
    classes_json = _find_up(folder, entries[0][0], "classes.json")
    if any(have) and classes_json is None:
        warnings.warn(f"{folder}: label files found but no classes.json naming their ids; "
                      f"labels are skipped", stacklevel=2)
    elif classes_json is not None:
        try:
            file_classes = ClassRegistry.from_json(read_json(classes_json))
        except (KeyError, TypeError) as e:
            raise ValueError(f"{classes_json}: expected ClassRegistry.to_json() "
                             f"records with id, name, prompts, thing, color ({e!r})") from None
        registry = classes if classes is not None else file_classes
        table = registry.remap_table(file_classes)
        thing = registry.thing_mask()
        if any(have):
            if not all(have):
                lacking = [p.name for p in sem_paths + inst_paths if not p.is_file()]
                raise FileNotFoundError(f"{folder}: labels are incomplete: " +
                                        _missing("label", lacking))
            semantic, instance = readers.label_stacks(sem_paths, inst_paths, table, thing, hw)
        mesh_path = _find_up(folder, entries[0][0], "gt_mesh.ply")
        if mesh_path is not None:
            gt_mesh = _read_label_mesh(mesh_path, table, thing)
    return Scene(rgb=rgb, depth=depth, K=K, c2w=c2w, names=names, classes=registry,
                 semantic=semantic, instance=instance, gt_mesh=gt_mesh,
                 name=name or folder.name, outdoor=False, source=str(folder))


def _indices_of(names: list[str]) -> list[int]:
    """Frame numbers from names 'frame-000020' / '20' when all parse and are unique, else 0..N-1."""
    found = [re.fullmatch(r"(?:frame-)?(\d+)", n) for n in names]
    if all(found):
        nums = [int(m.group(1)) for m in found]
        if len(set(nums)) == len(nums):
            return nums
    return list(range(len(names)))


def _matrix_text(m: np.ndarray) -> bytes:
    return ("\n".join(" ".join(f"{v:.17g}" for v in row) for row in m) + "\n").encode()


def save_sevenscenes(scene: Scene, folder: str | Path, *, color_format: str = "png",
                     depth_scale: float = 1000.0, jpeg_quality: int = 95) -> Path:
    """Write `scene` in the 7-Scenes layout above, one atomic file at a time; returns folder.

    Colour is PNG (lossless) or JPG; depth uint16 at `depth_scale` units per metre (rounded);
    labels, classes.json and gt_mesh.ply are written when the scene has them.
    """
    folder = Path(folder)
    if color_format not in ("png", "jpg"):
        raise ValueError(f"color_format must be 'png' or 'jpg', got {color_format!r}")
    K = np.asarray(scene.K, np.float64)
    if not np.allclose(K, K[:1], rtol=0, atol=1e-9):
        raise ValueError(f"{folder}: the 7-Scenes layout has one camera-intrinsics.txt, but the "
                         f"scene's frames have different K")
    folder.mkdir(parents=True, exist_ok=True)
    write_bytes(folder / "camera-intrinsics.txt", _matrix_text(K[0]))
    limit = np.iinfo(np.uint16).max - 1
    for i, num in enumerate(_indices_of(scene.names)):
        stem = folder / _frame_name(num)
        rgb = np.asarray(scene.rgb[i])
        if color_format == "png":
            write_png(f"{stem}.color.png", rgb)
        else:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:
                raise ValueError(f"{stem}.color.jpg: could not encode JPEG of shape {rgb.shape}")
            write_bytes(f"{stem}.color.jpg", buf.tobytes())
        d = np.asarray(scene.depth[i], np.float64)
        raw = np.rint(np.where(np.isfinite(d) & (d > 0), d, 0.0) * depth_scale)
        if raw.max(initial=0) > limit:
            raise ValueError(f"{stem}.depth.png: depth {d[np.isfinite(d)].max():.2f} m does not "
                             f"fit uint16 at depth_scale={depth_scale} units/m; lower depth_scale "
                             f"(and load with the same data.depth_scale)")
        write_png(f"{stem}.depth.png", raw.astype(np.uint16))
        write_bytes(f"{stem}.pose.txt", _matrix_text(scene.c2w[i]))
        if scene.has_labels:
            write_png(f"{stem}.semantic.png", np.asarray(scene.semantic[i]).astype(np.uint16))
            write_png(f"{stem}.instance.png", np.asarray(scene.instance[i]).astype(np.uint16))
    if scene.classes is not None:
        write_json(folder / "classes.json", scene.classes.to_json())
    if scene.gt_mesh is not None:
        _write_label_mesh(scene.gt_mesh, folder / "gt_mesh.ply")
    return folder


def _write_label_mesh(mesh, path: Path) -> None:
    attrs = getattr(mesh, "vertex_attributes", {})
    missing = [k for k in ("semantic", "instance") if k not in attrs]
    if missing:
        raise ValueError(f"{path}: gt_mesh needs vertex_attributes 'semantic' and 'instance', "
                         f"missing {missing}")
    colors = mesh.visual.vertex_colors if getattr(mesh.visual, "kind", None) == "vertex" else None
    out = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, vertex_colors=colors,
                          process=False)
    for k in ("semantic", "instance"):
        out.vertex_attributes[k] = np.asarray(attrs[k]).astype(np.uint16)
    write_bytes(path, trimesh.exchange.ply.export_ply(out, encoding="binary",
                                                      include_attributes=True))
