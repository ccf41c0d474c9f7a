"""Labelled meshes and point clouds in standard formats (PLY, GLB; trimesh and plyfile do the I/O).

Everything is written in the input's world frame, metres (docs/conventions.md), atomically.
The labelled PLY vertex element has exactly `x y z` (float32), `red green blue` (uint8) and
`semantic instance panoptic` (int32, panoptic = semantic * 1000 + instance); faces are
`vertex_indices` lists (uchar count, int32 indices). Stuff and void vertices are written with
instance 0 (stuff has no instances). `read_labelled_ply` reads all of it back.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import plyfile
import trimesh

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import palettes
from panrecon_jax.workdir import atomic_path, write_json

LABELLED_VERTEX_DTYPE = np.dtype([
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
    ("red", "u1"), ("green", "u1"), ("blue", "u1"),
    ("semantic", "<i4"), ("instance", "<i4"), ("panoptic", "<i4"),
])
COLOR_VERTEX_DTYPE = np.dtype(LABELLED_VERTEX_DTYPE.descr[:6])


def _check_geometry(path, vertices, faces):
    vertices = np.asarray(vertices, np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{path}: vertices must be [V, 3] metres, got shape {vertices.shape}")
    if not np.isfinite(vertices).all():
        raise ValueError(f"{path}: {np.count_nonzero(~np.isfinite(vertices).all(1))} vertices "
                         "are not finite")
    if faces is None:
        return vertices, None
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{path}: faces must be integer [F, 3], got {faces.dtype} "
                         f"{faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"{path}: face indices must be in 0..{len(vertices) - 1}, got "
                         f"{faces.min()}..{faces.max()}")
    return vertices, faces


def _check_colors(path, colors, n, name="rgb"):
    colors = np.asarray(colors)
    if colors.shape != (n, 3) or colors.dtype != np.uint8:
        raise ValueError(f"{path}: {name} must be uint8 [{n}, 3], got {colors.dtype} "
                         f"{colors.shape}")
    return colors


def _vertex_record(path, vertices, colors, semantic=None, instance=None, classes=None):
    """Structured vertex array: colour-only, or labelled when semantic/instance are given."""
    n = len(vertices)
    if semantic is None:
        rec = np.empty(n, COLOR_VERTEX_DTYPE)
    else:
        semantic, instance = palettes.check_labels(semantic, instance, classes, what=str(path))
        if semantic.shape != (n,):
            raise ValueError(f"{path}: semantic and instance must be [{n}] (one per vertex), "
                             f"got {semantic.shape}")
        rec = np.empty(n, LABELLED_VERTEX_DTYPE)
        rec["semantic"] = semantic
        rec["instance"] = instance
        rec["panoptic"] = palettes.panoptic_ids(semantic, instance)
    for i, axis in enumerate("xyz"):
        rec[axis] = vertices[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        rec[channel] = colors[:, i]
    return rec


def _write_ply(path, vertex_record, faces):
    """Binary little-endian PLY of a structured vertex array (+ triangle faces).

    Meshes go through trimesh's vectorised exporter, the record's fields passed as vertex
    attributes in order (it writes them with these names and types; tests read the header
    back); point clouds through plyfile, so the file has a vertex element only.
    """
    with atomic_path(path) as tmp:
        if faces is None:
            element = plyfile.PlyElement.describe(vertex_record, "vertex")
            plyfile.PlyData([element], text=False, byte_order="<").write(str(tmp))
            return
        xyz = np.stack([vertex_record[k] for k in "xyz"], -1)
        mesh = trimesh.Trimesh(vertices=xyz, faces=faces, process=False)
        for name in vertex_record.dtype.names[3:]:
            mesh.vertex_attributes[name] = vertex_record[name]
        tmp.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary",
                                                        include_attributes=True))


def write_panoptic_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
                        semantic: np.ndarray, instance: np.ndarray, classes: ClassRegistry,
                        *, rgb: np.ndarray | None = None) -> Path:
    """Write the labelled binary PLY (x y z red green blue semantic instance panoptic).

    vertices: float [V, 3] metres, world frame; faces: int [F, 3]; semantic, instance: int [V];
    rgb: uint8 [V, 3] vertex colour (default: the panoptic colouring of palettes.py).
    """
    vertices, faces = _check_geometry(path, vertices, faces)
    if rgb is None:
        rgb = palettes.panoptic_colors(semantic, instance, classes)
    rgb = _check_colors(path, rgb, len(vertices))
    _write_ply(path, _vertex_record(path, vertices, rgb, semantic, instance, classes), faces)
    return Path(path)


def write_colored_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
                       colors: np.ndarray) -> Path:
    """Write a plain vertex-coloured binary PLY (x y z red green blue) for any mesh viewer.

    vertices: float [V, 3] metres; faces: int [F, 3]; colors: uint8 [V, 3].
    """
    vertices, faces = _check_geometry(path, vertices, faces)
    colors = _check_colors(path, colors, len(vertices), "colors")
    _write_ply(path, _vertex_record(path, vertices, colors), faces)
    return Path(path)


def write_mesh_views(folder: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
                     semantic: np.ndarray, instance: np.ndarray, classes: ClassRegistry,
                     *, rgb: np.ndarray | None = None) -> dict[str, Path]:
    """Write mesh_rgb.ply (when rgb is given), mesh_semantic.ply, mesh_instance.ply, each coloured.

    Shapes as write_panoptic_mesh. Returns {'rgb'|'semantic'|'instance': path}.
    """
    folder = Path(folder)
    semantic, instance = palettes.check_labels(semantic, instance, classes, what=str(folder))
    views = {"semantic": palettes.semantic_colors(semantic, classes),
             "instance": palettes.instance_colors(instance)}
    if rgb is not None:
        views = {"rgb": rgb, **views}
    return {name: write_colored_mesh(folder / f"mesh_{name}.ply", vertices, faces, colors)
            for name, colors in views.items()}


def _rotation_to_y_up(up: np.ndarray) -> np.ndarray:
    """float [4, 4] rotation taking the unit vector `up` to +Y (glTF's up axis)."""
    up = np.asarray(up, np.float64)
    norm = np.linalg.norm(up)
    if up.shape != (3,) or not np.isfinite(norm) or norm == 0:
        raise ValueError(f"up must be a non-zero 3-vector, got {up}")
    out = np.eye(4)
    out[:3, :3] = trimesh.geometry.align_vectors(up / norm, [0.0, 1.0, 0.0])[:3, :3]
    return out


def write_glb(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              colors: np.ndarray, *, up: np.ndarray | None = None) -> Path:
    """Write a vertex-coloured .glb that browser viewers (three.js, model-viewer) open.

    vertices: float [V, 3] metres, world frame (kept as is in the buffer); faces: int [F, 3];
    colors: uint8 [V, 3]; up: world up vector [3]: when given, the node carries a rotation
    to glTF's +Y up so viewers show the scene upright.
    """
    vertices, faces = _check_geometry(path, vertices, faces)
    colors = _check_colors(path, colors, len(vertices), "colors")
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colors, process=False)
    transform = np.eye(4) if up is None else _rotation_to_y_up(up)
    scene = trimesh.Scene()
    scene.add_geometry(mesh, node_name="panoptic_mesh", geom_name="panoptic_mesh",
                       transform=transform)
    with atomic_path(path) as tmp:
        tmp.write_bytes(scene.export(file_type="glb"))
    return Path(path)


def write_pointcloud(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray,
                     semantic: np.ndarray, instance: np.ndarray, classes: ClassRegistry) -> Path:
    """Write a labelled binary PLY point cloud (same vertex properties as the panoptic mesh).

    points: float [P, 3] metres, world frame; colors: uint8 [P, 3]; semantic, instance: int [P].
    """
    points, _ = _check_geometry(path, points, None)
    colors = _check_colors(path, colors, len(points), "colors")
    _write_ply(path, _vertex_record(path, points, colors, semantic, instance, classes), None)
    return Path(path)


def read_labelled_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a PLY written here: 'vertices' [V, 3], 'rgb' [V, 3] uint8, 'faces' [F, 3] when present,
    and 'semantic', 'instance', 'panoptic' int32 [V] when present."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: PLY file not found")
    try:
        ply = plyfile.PlyData.read(str(path), known_list_len={"face": {"vertex_indices": 3}})
    except (plyfile.PlyParseError, ValueError) as e:
        raise ValueError(f"{path}: not a readable PLY ({e})") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: PLY has no 'vertex' element (has {names})")
    v = ply["vertex"].data
    fields = v.dtype.names
    missing = [k for k in ("x", "y", "z", "red", "green", "blue") if k not in fields]
    if missing:
        raise ValueError(f"{path}: vertex element lacks properties {missing}")
    # np.array copies: the arrays must not keep the memory-mapped file alive.
    out = {"vertices": np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64),
           "rgb": np.stack([v["red"], v["green"], v["blue"]], -1).astype(np.uint8)}
    for key in ("semantic", "instance", "panoptic"):
        if key in fields:
            out[key] = np.array(v[key], np.int32)
    if "face" in names:
        faces = ply["face"].data["vertex_indices"]
        if faces.dtype == object:
            if any(len(face) != 3 for face in faces[:1000]) or \
                    sum(len(face) for face in faces) != 3 * len(faces):
                raise ValueError(f"{path}: only triangle faces are supported")
            faces = np.concatenate(list(faces)) if len(faces) else np.zeros(0)
        out["faces"] = np.array(faces, np.int64).reshape(-1, 3)
    return out


def classes_json(classes: ClassRegistry) -> dict:
    """The label legend: id, name, thing/stuff, colour, prompt words; plus the id conventions."""
    items = [{"id": 0, "name": "void", "kind": "void", "thing": False, "color": [0, 0, 0],
              "prompts": []}]
    items += [{**d, "kind": "thing" if d["thing"] else "stuff"} for d in classes.to_json()]
    return {"panoptic": f"semantic * {palettes.PANOPTIC_DIVISOR} + instance",
            "void_id": 0, "instance_none": 0, "classes": items}


def write_classes_json(path: str | os.PathLike, classes: ClassRegistry) -> Path:
    """Write classes.json; `ClassRegistry.from_json(d['classes'][1:])` reads the registry back."""
    write_json(path, classes_json(classes))
    return Path(path)
