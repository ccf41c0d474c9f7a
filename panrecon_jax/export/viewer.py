"""export/viewer.html: one self-contained page that shows the labelled mesh in a browser.

The page embeds everything it needs, so it opens from disk (file://) with no network: the
vendored three.js bundle (vendor/three/, MIT) as a classic inline script (Chromium blocks ES
module imports from file://), and the mesh as base64 typed arrays: positions (float32,
centred, rotated to +Y up when the world up is known), faces (uint32), four uint8 colourings
(RGB, semantic, instance, panoptic; palettes.py) and per-vertex semantic and instance ids,
with the legend of classes.json and of the instances. Meshes above config.export.viewer_max_faces
faces are decimated for the page only, by vertex clustering on a voxel grid (each cluster keeps
the labels and colours of one of its vertices); the legend says so.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import meshes, palettes
from panrecon_jax.workdir import atomic_path

VENDOR_THREE = Path(__file__).parent / "vendor" / "three" / "three.viewer.min.js"
TEMPLATE = Path(__file__).parent / "viewer_template.html"
COLORINGS = ("rgb", "semantic", "instance", "panoptic")


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int,
                     *, grow: float = 1.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a voxel grid until at most max_faces faces remain.

    vertices: float [V, 3] m; faces: int [F, 3]. Returns (positions [V', 3] = cluster means,
    faces [F', 3] without degenerate or repeated triangles, keep [V'] the index of one input
    vertex per cluster, whose labels and colours the cluster takes).
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if max_faces <= 0:
        raise ValueError(f"config.export.viewer_max_faces must be > 0, got {max_faces}")
    if len(faces) <= max_faces:
        return vertices, faces, np.arange(len(vertices))
    lo = vertices.min(0)
    area = np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                   vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1).sum() / 2
    voxel = max(np.sqrt(2.0 * area / max_faces), 1e-9)  # ~2 triangles per voxel face of surface
    while True:
        cell = np.floor((vertices - lo) / voxel).astype(np.int64)
        _, keep, cluster = np.unique(cell, axis=0, return_index=True, return_inverse=True)
        cluster = cluster.reshape(-1)
        f = cluster[faces]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        f = f[np.unique(np.sort(f, axis=1), axis=0, return_index=True)[1]]
        if len(f) <= max_faces:
            break
        voxel *= grow
    counts = np.bincount(cluster, minlength=len(keep)).astype(np.float64)
    positions = np.stack([np.bincount(cluster, vertices[:, i], len(keep)) for i in range(3)],
                         -1) / counts[:, None]
    return positions, f, keep


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def viewer_payload(vertices: np.ndarray, faces: np.ndarray, semantic: np.ndarray,
                   instance: np.ndarray, classes: ClassRegistry, *,
                   rgb: np.ndarray | None = None, up: np.ndarray | None = None,
                   max_faces: int) -> dict:
    """The JSON the page reads: mesh arrays (base64, little-endian) and the legend.

    vertices: float [V, 3] m world; faces: int [F, 3]; semantic, instance: int [V];
    rgb: uint8 [V, 3] or None (the RGB colouring is then unavailable); up: world up [3].
    """
    semantic, instance = palettes.check_labels(semantic, instance, classes, what="viewer mesh")
    n_in, f_in = len(vertices), len(faces)
    pos, f, keep = cluster_decimate(vertices, faces, int(max_faces))
    sem, ins = semantic[keep], instance[keep]
    pos = pos - (pos.min(0) + pos.max(0)) / 2  # centred: float32 keeps mm detail far from 0
    if up is not None:
        pos = pos @ meshes._rotation_to_y_up(up)[:3, :3].T
    colors = {"semantic": palettes.semantic_colors(sem, classes),
              "instance": palettes.instance_colors(ins),
              "panoptic": palettes.panoptic_colors(sem, ins, classes)}
    if rgb is not None:
        colors["rgb"] = np.asarray(rgb, np.uint8)[keep]
    legend = meshes.classes_json(classes)["classes"]  # counts: vertices of the full mesh
    counts = np.bincount(semantic, minlength=classes.num_classes + 1)
    for item in legend:
        item["vertices"] = int(counts[item["id"]])
    ids, first, n_ins = np.unique(instance, return_index=True, return_counts=True)
    pan = palettes.panoptic_colors(semantic[first], ids, classes)
    instances = [{"id": int(i), "class": int(semantic[j]), "vertices": int(n),
                  "color": c.tolist()}
                 for i, j, n, c in zip(ids, first, n_ins, pan) if i > 0]
    return {"vertices": len(pos), "faces": len(f), "input_vertices": n_in,
            "input_faces": f_in, "positions": _b64(pos, "<f4"), "indices": _b64(f, "<u4"),
            "semantic": _b64(sem, "<u2"), "instance": _b64(ins, "<u2"),
            "colors": {k: _b64(v, "u1") for k, v in colors.items()},
            "classes": legend, "instances": instances}


def _script_safe(text: str) -> str:
    """Text that can sit inside a <script> element (no '</script' or '<!--' in it)."""
    return text.replace("</", "<\\/").replace("<!--", "<\\!--")


def write_viewer(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
                 semantic: np.ndarray, instance: np.ndarray, classes: ClassRegistry, *,
                 rgb: np.ndarray | None = None, up: np.ndarray | None = None,
                 max_faces: int, title: str = "panrecon_jax") -> Path:
    """Write the self-contained viewer page (shapes as viewer_payload); returns its path."""
    payload = viewer_payload(vertices, faces, semantic, instance, classes, rgb=rgb, up=up,
                             max_faces=max_faces)
    three = VENDOR_THREE.read_text(encoding="utf-8")
    if "</script" in three.lower():
        raise ValueError(f"{VENDOR_THREE}: contains '</script' and cannot be inlined")
    html = TEMPLATE.read_text(encoding="utf-8")
    html = html.replace("{{TITLE}}", json.dumps(str(title))[1:-1].replace("<", "&lt;"))
    html = html.replace("/*{{THREE}}*/", three)
    html = html.replace("/*{{DATA}}*/null", _script_safe(json.dumps(payload)))
    with atomic_path(path) as tmp:
        tmp.write_text(html, encoding="utf-8")
    return Path(path)
