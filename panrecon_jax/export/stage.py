"""The export stage: everything a user opens, written into <workdir>/export/ (docs/workdir.md).

    panoptic_mesh.ply         x y z red green blue semantic instance panoptic (meshes.py)
    mesh_rgb.ply, mesh_semantic.ply, mesh_instance.ply     the mesh coloured three ways
    panoptic.glb              panoptic colours, upright for browser viewers (config.export.glb)
    pointcloud.ply            labelled points with colours (the mesh vertices by default)
    classes.json              the label legend
    viewer.html               self-contained browser viewer (viewer.py; config.export.viewer)
    scannet/                  ScanNet benchmark label files (scannet.py; config.export.scannet)
    renders/<view>_*.png      test views and path_000 ... along a smooth novel-view path
    done.json                 written last: the stage is complete
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Mapping, Sequence

import ml_collections
import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import meshes, palettes, renders, scannet, viewer
from panrecon_jax.workdir import write_json


def path_keys(c2w: np.ndarray, max_keys: int = 8) -> np.ndarray:
    """float [K, 4, 4]: at most max_keys poses spread evenly over c2w [N, 4, 4] (keeps ends)."""
    c2w = renders.check_poses(c2w)
    idx = np.unique(np.round(np.linspace(0, len(c2w) - 1, min(max_keys, len(c2w)))))
    return c2w[idx.astype(int)]


def write_exports(workdir: str | os.PathLike, classes: ClassRegistry,
                  export_cfg: ml_collections.ConfigDict, *,
                  mesh: Mapping[str, np.ndarray],
                  points: Mapping[str, np.ndarray] | None = None,
                  render_fn: renders.RenderFn | None = None,
                  views: Mapping[str, np.ndarray] | None = None,
                  up: np.ndarray | None = None, scene: str = "") -> dict:
    """Write <workdir>/export/; return {'files': [...], 'seconds': {step: s}} (also done.json).

    mesh: 'vertices' float [V, 3] m world, 'faces' int [F, 3], 'semantic', 'instance' int [V],
      optional 'rgb' uint8 [V, 3];
    points: 'points' [P, 3] m, 'colors' uint8 [P, 3], 'semantic', 'instance' [P]
      (default the mesh vertices);
    render_fn: see renders.py; views: 'K' [N, 3, 3] or [3, 3], 'c2w' [N, 4, 4], 'names' [N],
      'height', 'width' of the test views rendered at config.export.render_scale, whose poses
      also key the novel-view path of config.export.path_frames views (rendered at
      config.export.path_scale of the test-view size); optional
      'depth_range' (near, far) m for every depth colour map;
    up: world up [3] for the GLB and the viewer (default none: the world frame as is);
    scene: the ScanNet files' name stem (config.export.scannet_scene wins; default the
      workdir's folder name).
    """
    out = Path(workdir) / "export"
    seconds, files = {}, []

    def step(name, fn):
        t0 = time.perf_counter()
        result = fn()
        seconds[name] = time.perf_counter() - t0
        return result

    v, f = mesh["vertices"], mesh["faces"]
    sem, ins = palettes.check_labels(mesh["semantic"], mesh["instance"], classes,
                                     what="export mesh")
    rgb = mesh.get("rgb")
    files.append(step("panoptic_mesh", lambda: meshes.write_panoptic_mesh(
        out / "panoptic_mesh.ply", v, f, sem, ins, classes, rgb=rgb)))
    files += step("mesh_views", lambda: list(meshes.write_mesh_views(
        out, v, f, sem, ins, classes, rgb=rgb).values()))
    if export_cfg.glb:
        files.append(step("glb", lambda: meshes.write_glb(
            out / "panoptic.glb", v, f, palettes.panoptic_colors(sem, ins, classes), up=up)))
    if points is None:
        colors = rgb if rgb is not None else palettes.panoptic_colors(sem, ins, classes)
        points = {"points": v, "colors": colors, "semantic": sem, "instance": ins}
    files.append(step("pointcloud", lambda: meshes.write_pointcloud(
        out / "pointcloud.ply", points["points"], points["colors"], points["semantic"],
        points["instance"], classes)))
    files.append(meshes.write_classes_json(out / "classes.json", classes))
    name = str(export_cfg.scannet_scene) or scene or Path(workdir).resolve().name
    if export_cfg.viewer:
        files.append(step("viewer", lambda: viewer.write_viewer(
            out / "viewer.html", v, f, sem, ins, classes, rgb=rgb, up=up,
            max_faces=int(export_cfg.viewer_max_faces), title=name)))
    if export_cfg.scannet:
        files += step("scannet", lambda: scannet.write_scannet(
            out / "scannet", name, v, sem, ins, classes,
            confidence=scannet.association_confidence(workdir, int(ins.max(initial=0)) + 1),
            target_mesh=str(export_cfg.scannet_mesh)))
    if render_fn is not None and views is not None:
        files += step("renders", lambda: _render_views(out / "renders", render_fn, views,
                                                       classes, export_cfg))
    summary = {"files": sorted(str(p.relative_to(out)) for p in files), "seconds": seconds}
    write_json(out / "done.json", summary)
    return summary


def _render_views(folder: Path, render_fn: renders.RenderFn, views: Mapping,
                  classes: ClassRegistry, export_cfg: ml_collections.ConfigDict) -> list[Path]:
    c2w = renders.check_poses(views["c2w"], what="export views c2w")
    K = np.asarray(views["K"], np.float64)
    K = np.broadcast_to(K, (len(c2w), 3, 3)) if K.shape == (3, 3) else K
    if K.shape != (len(c2w), 3, 3):
        raise ValueError(f"export views: K must be [3, 3] or [{len(c2w)}, 3, 3], got {K.shape}")
    scale = float(export_cfg.render_scale)
    scaled = [renders.scaled_camera(k, int(views["height"]), int(views["width"]), scale)
              for k in K]
    Ks = np.stack([s[0] for s in scaled])
    h, w = scaled[0][1], scaled[0][2]
    names = views.get("names")
    names: Sequence[str] = [f"test_{i:03d}" for i in range(len(c2w))] if names is None \
        else [str(n) for n in names]
    depth_range = views.get("depth_range")
    written = renders.write_renders(folder, render_fn, Ks, c2w, h, w, classes, names=names,
                                    depth_range=depth_range)
    n_path = int(export_cfg.path_frames)
    if n_path > 0:
        path_scale = float(export_cfg.path_scale)
        k_path, h_path, w_path = renders.scaled_camera(Ks[0], h, w, path_scale)
        written.update(renders.write_path_renders(folder, render_fn, k_path, path_keys(c2w),
                                                  n_path, h_path, w_path, classes,
                                                  depth_range=depth_range))
    return [p for kinds in written.values() for p in kinds.values()]
