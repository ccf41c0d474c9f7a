"""Mesh extraction from an SDF: coarse-to-fine grid, marching cubes, clean-up, PLY with labels.

Meshes leave this module in WORLD coordinates (metres, the input's frame); the SDF is
queried in normalised coordinates (docs/conventions.md). Vertex normals are the normalised
SDF gradient at the vertex, so they point outward (towards increasing SDF).
"""

from __future__ import annotations

import os
import weakref
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import trimesh
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.geometry.grid import SdfFn, SdfGrid, evaluate_grid, grid_spec
from panrecon_jax.workdir import atomic_path

_GRADIENTS: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()
_PLY_CORE = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha"}


def _gradient_fn(sdf_fn: SdfFn, with_params: bool):
    """Jitted batched SDF gradient (one VJP of the summed SDF), cached per sdf_fn."""
    try:
        cache = _GRADIENTS.setdefault(sdf_fn, {})
    except TypeError:
        cache = {}
    if with_params not in cache:
        def grad(params, x):
            f = (lambda y: sdf_fn(params, y)) if with_params else sdf_fn
            out, vjp = jax.vjp(lambda y: jnp.reshape(f(y), (y.shape[0],)), x)
            return vjp(jnp.ones_like(out))[0]
        cache[with_params] = jax.jit(grad)
    return cache[with_params]


def sdf_gradient(sdf_fn: SdfFn, x_n: np.ndarray, *, chunk: int, params: Any = None) -> np.ndarray:
    """SDF gradient float32 [P, 3] at normalised points x_n [P, 3], in fixed padded chunks."""
    fn = _gradient_fn(sdf_fn, params is not None)
    x_n = np.asarray(x_n, np.float32)
    outs = []
    for start in range(0, len(x_n), chunk):
        part = x_n[start:start + chunk]
        if len(part) < chunk:
            part = np.pad(part, ((0, chunk - len(part)), (0, 0)))
        outs.append(fn(params, part))
    if not outs:
        return np.zeros((0, 3), np.float32)
    return np.concatenate([np.asarray(o) for o in outs])[:len(x_n)]


def fragment_keep_mask(faces: np.ndarray, num_vertices: int, *,
                       min_fragment_frac: float) -> np.ndarray:
    """bool [F]: faces of pieces with >= min_fragment_frac of the largest piece's faces."""
    if len(faces) == 0 or min_fragment_frac <= 0:
        return np.ones(len(faces), bool)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = scipy.sparse.coo_matrix((np.ones(len(edges), np.int8), (edges[:, 0], edges[:, 1])),
                                    shape=(num_vertices, num_vertices))
    _, vlabel = connected_components(graph, directed=False)
    flabel = vlabel[faces[:, 0]]
    counts = np.bincount(flabel)
    return counts[flabel] >= min_fragment_frac * counts.max()


def extract_mesh(sdf_fn: SdfFn, norm: SceneNorm, *, resolution: int, chunk: int,
                 min_fragment_frac: float, block: int = 4, margin: float = 1.5,
                 params: Any = None, coarse_to_fine: bool = True) -> trimesh.Trimesh:
    """Zero level of `sdf_fn` over the scene box as a world-frame Trimesh with outward normals.

    sdf_fn(x_n [M, 3]) -> [M] in normalised units (sdf_fn(params, x_n) when params is given);
    resolution: grid points along the box's longest axis; chunk: points per SDF query.
    Raises ValueError when the SDF has no zero crossing on the grid.
    """
    spec = grid_spec(norm, resolution=resolution, block=block)
    grid = evaluate_grid(sdf_fn, spec, chunk=chunk, margin=margin,
                         coarse_to_fine=coarse_to_fine, params=params)
    return mesh_from_grid(grid, sdf_fn, norm, chunk=chunk, min_fragment_frac=min_fragment_frac,
                          params=params)


def mesh_from_grid(grid: SdfGrid, sdf_fn: SdfFn, norm: SceneNorm, *, chunk: int,
                   min_fragment_frac: float, params: Any = None) -> trimesh.Trimesh:
    """Marching cubes on the refined cells of `grid`, fragment removal, SDF-gradient normals."""
    spec, vals = grid.spec, grid.values
    if not (np.nanmin(vals) < 0 < np.nanmax(vals)):
        raise ValueError(f"SDF has no zero crossing on the {spec.shape} grid "
                         f"(range {np.nanmin(vals):.3g}..{np.nanmax(vals):.3g}); nothing to mesh")
    # skimage's "descent" winds the faces so that their normals point to increasing values
    verts, faces, _, _ = marching_cubes(
        vals, level=0.0, spacing=(spec.voxel,) * 3, gradient_direction="descent",
        mask=grid.cells, allow_degenerate=False)
    keep = fragment_keep_mask(faces, len(verts), min_fragment_frac=min_fragment_frac)
    used = np.zeros(len(verts), bool)
    used[faces[keep].reshape(-1)] = True
    remap = np.cumsum(used) - 1
    faces = remap[faces[keep]]
    verts_n = verts[used] + spec.origin
    normals = sdf_gradient(sdf_fn, verts_n, chunk=chunk, params=params).astype(np.float64)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    ok = np.isfinite(length[:, 0]) & (length[:, 0] > 1e-12)
    mesh = trimesh.Trimesh(vertices=norm.to_world(verts_n), faces=faces, process=False)
    if not ok.all():  # fall back to the face-winding normals
        normals[~ok] = mesh.vertex_normals[~ok]
        length[~ok] = 1.0
    mesh.vertex_normals = normals / length
    return mesh


def save_mesh_ply(mesh: trimesh.Trimesh, path: str | os.PathLike,
                  vertex_attrs: Mapping[str, np.ndarray] | None = None) -> None:
    """Write a binary PLY atomically with extra per-vertex properties (int or float [V])."""
    out = mesh.copy()
    has_normals = "vertex_normals" in mesh._cache
    if has_normals:  # copy() drops cached normals; keep the SDF-gradient ones
        out.vertex_normals = np.asarray(mesh.vertex_normals)
    out.vertex_attributes = {}
    for name, arr in (vertex_attrs or {}).items():
        arr = np.asarray(arr)
        if arr.shape != (len(mesh.vertices),) or arr.dtype.kind not in "iuf":
            raise ValueError(f"{path}: vertex attribute {name!r} must be int or float "
                             f"[{len(mesh.vertices)}], got {arr.dtype} {arr.shape}")
        if name in _PLY_CORE:
            raise ValueError(f"{path}: vertex attribute name {name!r} is reserved in PLY")
        out.vertex_attributes[name] = arr
    data = trimesh.exchange.ply.export_ply(out, encoding="binary",
                                           vertex_normal=has_normals,
                                           include_attributes=True)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def load_mesh_ply(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read a PLY written by save_mesh_ply; extra properties land in mesh.vertex_attributes."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(path, file_type="ply", process=False)
    except Exception as e:  # trimesh raises several types on corrupt files
        raise ValueError(f"{path}: not a readable PLY mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{path}: expected a triangle mesh, got {type(mesh).__name__}")
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is not None and raw.dtype.names:
        for name in raw.dtype.names:
            if name not in _PLY_CORE and raw[name].ndim == 1:
                mesh.vertex_attributes[name] = np.asarray(raw[name])
        if {"nx", "ny", "nz"} <= set(raw.dtype.names):  # keep the stored (SDF) normals
            mesh.vertex_normals = np.stack([raw["nx"], raw["ny"], raw["nz"]], -1)
    return mesh
