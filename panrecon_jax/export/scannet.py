"""export/scannet/: label files in the ScanNet benchmark's submission format.

    scannet/semantic/<scene>.txt           one NYU40 id per vertex, one per line
    scannet/instance/<scene>.txt           lines 'pred_mask/<scene>_<k>.txt <class id> <confidence>'
    scannet/instance/pred_mask/<scene>_<k>.txt   one 0/1 per vertex, one per line
    scannet/README.md                      mesh, class-id table, unmapped classes, confidences

The vertices are those of our exported mesh, or of a given mesh (config.export.scannet_mesh,
e.g. the scene's `<scene>_vh_clean_2.ply` that the benchmark scores), whose vertices take the
labels of their nearest vertex of ours (scipy cKDTree; both in the input's world frame,
metres). Our classes map to NYU40 ids by name (the class name, else one of its prompt words);
a class with no NYU40 name gets 0 (unannotated) and is listed in README.md, and its instances
are not written. An instance's confidence is the mean score of the 2D masks the association
matched to it (association/scores.npz), 1.0 where the run has no such scores.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.workdir import write_bytes

# NYU40 class ids and names, as in ScanNet's scannetv2-labels.combined.tsv ('refridgerator' is
# the tsv's spelling; 'refrigerator' is accepted too).
NYU40 = {
    "wall": 1, "floor": 2, "cabinet": 3, "bed": 4, "chair": 5, "sofa": 6, "table": 7,
    "door": 8, "window": 9, "bookshelf": 10, "picture": 11, "counter": 12, "blinds": 13,
    "desk": 14, "shelves": 15, "curtain": 16, "dresser": 17, "pillow": 18, "mirror": 19,
    "floor mat": 20, "clothes": 21, "ceiling": 22, "books": 23, "refridgerator": 24,
    "refrigerator": 24, "television": 25, "paper": 26, "towel": 27, "shower curtain": 28,
    "box": 29, "whiteboard": 30, "person": 31, "night stand": 32, "toilet": 33, "sink": 34,
    "lamp": 35, "bathtub": 36, "bag": 37, "otherstructure": 38, "otherfurniture": 39,
    "otherprop": 40,
}


def nyu40_ids(classes: ClassRegistry) -> np.ndarray:
    """int [C + 1]: the NYU40 id of each of our class ids (0 = void or no NYU40 name)."""
    out = np.zeros(classes.num_classes + 1, np.int64)
    for i, c in enumerate(classes.classes):
        for word in (c.name, *c.prompts):
            key = word.strip().lower()
            if key in NYU40:
                out[i + 1] = NYU40[key]
                break
    return out


def association_confidence(workdir: str | os.PathLike, num_ids: int) -> np.ndarray | None:
    """float [num_ids]: per global instance id, the mean score of its matched 2D masks.

    Reads <workdir>/association/scores.npz (instance_score [frames, N + 1], 0 = not matched in
    that frame); ids never matched or beyond N get 1.0, ids split off an instance (the
    association's instance_parent) their parent's; None when the file does not exist.
    """
    path = Path(workdir) / "association" / "scores.npz"
    if not path.is_file():
        return None
    conf = np.ones(num_ids)
    with np.load(path) as z:
        if "instance_score" not in z:
            raise ValueError(f"{path}: expected an 'instance_score' array [frames, N + 1]")
        scores = np.asarray(z["instance_score"], np.float64)
    if scores.ndim != 2:
        raise ValueError(f"{path}: instance_score must be [frames, N + 1], got {scores.shape}")
    n = min(num_ids, scores.shape[1])
    matched = scores[:, :n] > 0
    seen = matched.any(0)
    mean = np.where(matched, scores[:, :n], 0).sum(0) / np.maximum(matched.sum(0), 1)
    conf[:n] = np.where(seen, mean, 1.0)
    vertices = path.parent / "vertices.npz"
    if vertices.is_file():  # a split id (association/connectivity.py) has its parent's
        with np.load(vertices) as z:
            parent = np.asarray(z["instance_parent"]) if "instance_parent" in z else None
        if parent is not None:
            m = min(num_ids, parent.size)
            conf[:m] = conf[np.minimum(parent[:m], num_ids - 1)]
    return conf


def read_mesh_vertices(path: str | os.PathLike) -> np.ndarray:
    """float [V, 3]: the vertices of a PLY mesh (the mesh the benchmark labels)."""
    import plyfile

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config.export.scannet_mesh: {path} not found (expected a PLY "
                                "mesh, e.g. <scene>_vh_clean_2.ply)")
    try:
        v = plyfile.PlyData.read(str(path))["vertex"].data
        return np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64)
    except (KeyError, ValueError, plyfile.PlyParseError) as e:
        raise ValueError(f"config.export.scannet_mesh: {path} is not a PLY with vertex x y z "
                         f"({e})") from None


def transfer_labels(source: np.ndarray, target: np.ndarray, *labels: np.ndarray):
    """Each label array [S] of the source vertices [S, 3], taken at the target vertices [T, 3]
    from their nearest source vertex (same frame and units)."""
    _, nearest = cKDTree(np.asarray(source, np.float64)).query(np.asarray(target, np.float64))
    return tuple(np.asarray(lab)[nearest] for lab in labels)


def _lines(values: np.ndarray) -> str:
    return "\n".join(map(str, np.asarray(values).tolist())) + "\n"


def _mask_lines(mask: np.ndarray) -> bytes:
    """b'0\\n1\\n...' of a bool mask [V], built as bytes (masks are many and long)."""
    out = np.full(2 * len(mask), ord("\n"), np.uint8)
    out[0::2] = ord("0") + np.asarray(mask, np.uint8)
    return out.tobytes()


def write_text(path: Path, text: str | bytes) -> Path:
    """Write a text file atomically; returns its path."""
    write_bytes(path, text if isinstance(text, bytes) else text.encode("utf-8"))
    return path


def write_scannet(folder: str | os.PathLike, scene: str, vertices: np.ndarray,
                  semantic: np.ndarray, instance: np.ndarray, classes: ClassRegistry, *,
                  confidence: np.ndarray | None = None,
                  target_mesh: str | os.PathLike = "") -> list[Path]:
    """Write the ScanNet semantic and instance files for one scene; returns the files written.

    vertices: float [V, 3] m of our mesh; semantic, instance: int [V] (checked ids);
    confidence: float [>= max instance + 1] per instance id (default 1.0);
    target_mesh: PLY whose vertices are labelled instead of ours ("" = ours).
    """
    if not scene or any(ch in scene for ch in "/\\ \n"):
        raise ValueError(f"ScanNet scene name must be a non-empty file stem, got {scene!r} "
                         "(config.export.scannet_scene / config.data.scene / config.name)")
    folder = Path(folder)
    semantic = np.asarray(semantic, np.int64)
    instance = np.asarray(instance, np.int64)
    target = "our exported mesh (panoptic_mesh.ply)"
    if str(target_mesh):
        target_v = read_mesh_vertices(target_mesh)
        semantic, instance = transfer_labels(vertices, target_v, semantic, instance)
        target = f"{target_mesh} (labels of the nearest vertex of panoptic_mesh.ply)"
    table = nyu40_ids(classes)
    files = [write_text(folder / "semantic" / f"{scene}.txt", _lines(table[semantic]))]
    ids = np.unique(instance[instance > 0])
    conf = np.ones(int(ids.max(initial=0)) + 1) if confidence is None else np.asarray(confidence)
    if len(conf) <= ids.max(initial=0):
        raise ValueError(f"confidence has {len(conf)} entries; instance ids go up to {ids.max()}")
    for stale in (folder / "instance" / "pred_mask").glob(f"{scene}_*.txt"):
        stale.unlink()  # masks of an earlier export of this scene
    lines, skipped = [], []
    for k in ids:
        mask = instance == k
        cls = int(np.bincount(semantic[mask]).argmax())  # the instance's majority class
        if table[cls] == 0:
            skipped.append(int(k))
            continue
        name = f"pred_mask/{scene}_{int(k):03d}.txt"
        files.append(write_text(folder / "instance" / name, _mask_lines(mask)))
        lines.append(f"{name} {int(table[cls])} {float(conf[k]):.4f}")
    files.append(write_text(folder / "instance" / f"{scene}.txt",
                            "".join(line + "\n" for line in lines)))
    files.append(write_text(folder / "README.md", _readme(scene, classes, table, target,
                                                          len(semantic), len(lines), skipped,
                                                          confidence is not None)))
    return files


def _readme(scene, classes, table, target, n_vertices, n_instances, skipped, scored) -> str:
    rows = "\n".join(f"| {i + 1} | {c.name} | {int(table[i + 1]) or 'unmapped (0)'} |"
                     for i, c in enumerate(classes.classes))
    unmapped = [c.name for i, c in enumerate(classes.classes) if table[i + 1] == 0]
    conf = ("the mean score of the 2D masks the association matched to the instance "
            "(1.0 for an instance no mask was matched to)" if scored else
            "1.0 (the run has no association scores)")
    return (f"# ScanNet benchmark files of {scene}\n\n"
            f"Vertices: {n_vertices}, of {target}.\n\n"
            f"- `semantic/{scene}.txt`: one NYU40 id per vertex (0 = void or unmapped).\n"
            f"- `instance/{scene}.txt`: lines `pred_mask/<file> <NYU40 id> <confidence>`, "
            f"{n_instances} instances; each mask file holds one 0/1 per vertex.\n"
            f"- Confidence: {conf}.\n"
            f"- Classes without an NYU40 name (id 0, their instances not written): "
            f"{', '.join(unmapped) or 'none'}"
            + (f"; instances left out: {skipped}" if skipped else "") + ".\n\n"
            "| our id | class | NYU40 id |\n|---|---|---|\n" + rows + "\n")
