"""Analytic shapes of the synthetic scenes: ray intersection, normals and labelled meshes.

Every part is a canonical shape in its own local frame, placed by a rotation `R` (columns =
local axes in world) and a `center`: world = center + R @ local. Canonical shapes, with
`size` = half extents of the local bounding box:
  box       |x| <= sx, |y| <= sy, |z| <= sz
  cylinder  x^2 + y^2 <= sx^2, |z| <= sz (axis = local z; sy = sx)
  sphere    |p| = sx (sy = sz = sx)
  quad      |x| <= sx, |y| <= sy, z = 0 (a one-sided-agnostic rectangle)
Rays share one origin per frame; directions need not be unit, so with camera directions of
z = 1 the hit parameter t is the z-depth. The meshes are built from the very same shapes and
inscribed (vertices on the surface), with chord errors kept below `CHORD_TOL_M`.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import trimesh

KINDS = ("box", "cylinder", "sphere", "quad")
BOX, CYLINDER, SPHERE, QUAD = range(4)
TEXTURES = ("solid", "checker", "stripes", "noise")
SOLID, CHECKER, STRIPES, NOISE = range(4)
CHORD_TOL_M = 5e-4  # max distance between a curved surface and its inscribed mesh
T_MIN = 1e-4  # hits closer than this along the ray are ignored (metres of z-depth)


@dataclasses.dataclass(frozen=True)
class Part:
    """One analytic shape with its labels and procedural texture (see module docstring)."""

    kind: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    R: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    semantic: int = 0
    instance: int = 0
    texture: int = SOLID
    color_a: tuple[float, float, float] = (0.7, 0.7, 0.7)  # albedo in [0, 1]
    color_b: tuple[float, float, float] = (0.3, 0.3, 0.3)
    tex_scale: float = 0.1  # metres per texture cell
    tex_seed: int = 0


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about world z by `yaw` radians (local +x -> (cos, sin, 0))."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axes_matrix(x_axis, y_axis) -> np.ndarray:
    """Rotation whose local x, y axes are the given (orthogonal) world vectors; z = x cross y."""
    x = np.asarray(x_axis, np.float64)
    x = x / np.linalg.norm(x)
    y = np.asarray(y_axis, np.float64)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


@dataclasses.dataclass(frozen=True)
class PartSet:
    """Structure of arrays over P parts, for vectorised gathers after ray casting."""

    kind: np.ndarray  # int32 [P]
    center: np.ndarray  # float64 [P, 3] metres
    size: np.ndarray  # float64 [P, 3] metres (half extents)
    R: np.ndarray  # float64 [P, 3, 3]
    semantic: np.ndarray  # int32 [P]
    instance: np.ndarray  # int32 [P]
    texture: np.ndarray  # int32 [P]
    color_a: np.ndarray  # float32 [P, 3]
    color_b: np.ndarray  # float32 [P, 3]
    tex_scale: np.ndarray  # float64 [P]
    tex_seed: np.ndarray  # int64 [P]

    @classmethod
    def pack(cls, parts: Sequence[Part]) -> "PartSet":
        if not parts:
            raise ValueError("a synthetic scene needs at least one part")
        for i, p in enumerate(parts):
            if p.kind not in range(len(KINDS)) or p.texture not in range(len(TEXTURES)):
                raise ValueError(f"part {i}: kind {p.kind} / texture {p.texture} unknown")
            if p.size[0] <= 0 or (p.kind in (BOX, QUAD) and p.size[1] <= 0) or p.tex_scale <= 0:
                raise ValueError(f"part {i} ({KINDS[p.kind]}): sizes and tex_scale must be > 0, "
                                 f"got size {p.size}, tex_scale {p.tex_scale}")
        arr = lambda f, dt: np.asarray([getattr(p, f) for p in parts], dt)  # noqa: E731
        kind, size = arr("kind", np.int32), arr("size", np.float64)
        size[kind == CYLINDER, 1] = size[kind == CYLINDER, 0]
        size[kind == SPHERE] = size[kind == SPHERE, :1]
        return cls(kind=kind, center=arr("center", np.float64),
                   size=size, R=np.stack([np.asarray(p.R, np.float64)
                                                             for p in parts]),
                   semantic=arr("semantic", np.int32), instance=arr("instance", np.int32),
                   texture=arr("texture", np.int32), color_a=arr("color_a", np.float32),
                   color_b=arr("color_b", np.float32), tex_scale=arr("tex_scale", np.float64),
                   tex_seed=arr("tex_seed", np.int64))

    def __len__(self) -> int:
        return len(self.kind)

    def corners(self) -> np.ndarray:
        """World corners float64 [P, 8, 3] of every part's local bounding box."""
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T
        local = signs[None] * self.size[:, None, :]
        return self.center[:, None, :] + np.einsum("pij,pkj->pki", self.R, local)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned boxes (lo, hi), float64 [P, 3] each."""
        c = self.corners()
        return c.min(axis=1), c.max(axis=1)

    def inside_aabbs(self, points: np.ndarray, *, margin: float) -> np.ndarray:
        """bool [M]: world points [M, 3] within `margin` m of some part's bounding box."""
        lo, hi = self.aabb()
        p = np.asarray(points, np.float64)[:, None, :]
        return ((p >= lo - margin) & (p <= hi + margin)).all(-1).any(-1)


# ---- ray intersection, local frame: origin o [3], directions d [..., 3] -> t [...] --------
def _first_root(o: np.ndarray, d: np.ndarray, r: float, dims: slice) -> np.ndarray:
    """Nearer root of |o + t d|^2 = r^2 over the axes `dims` (inf where the ray misses)."""
    dd = d[..., dims]
    a = np.einsum("...i,...i->...", dd, dd)
    b = 2.0 * (dd @ o[dims])
    c = float(o[dims] @ o[dims]) - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    return np.where((disc >= 0) & (a > 0) & (t > T_MIN), t, np.inf)


def intersect_box(o, d, size):
    tnear = np.full(d.shape[:-1], -np.inf)
    tfar = np.full(d.shape[:-1], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):  # slab test, one axis at a time (faster than reducing a 3-axis)
            inv = 1.0 / d[..., a]
            t1 = (-size[a] - o[a]) * inv
            t2 = (size[a] - o[a]) * inv
            np.fmax(tnear, np.fmin(t1, t2), out=tnear)
            np.fmin(tfar, np.fmax(t1, t2), out=tfar)
    return np.where((tnear <= tfar) & (tnear > T_MIN), tnear, np.inf)


def intersect_cylinder(o, d, size):
    r, h = size[0], size[2]
    t_side = _first_root(o, d, r, slice(0, 2))
    z = o[2] + t_side * d[..., 2]
    t_side = np.where(np.abs(z) <= h, t_side, np.inf)
    if abs(o[2]) <= h:  # beside the cylinder: a cap can never be the first hit
        return t_side
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cap = (np.sign(o[2]) * h - o[2]) / d[..., 2]
    x = o[0] + t_cap * d[..., 0]
    y = o[1] + t_cap * d[..., 1]
    t_cap = np.where((t_cap > T_MIN) & (x * x + y * y <= r * r), t_cap, np.inf)
    return np.fmin(t_side, t_cap)


def intersect_sphere(o, d, size):
    return _first_root(o, d, size[0], slice(0, 3))


def intersect_quad(o, d, size):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[..., 2]
    x = o[0] + t * d[..., 0]
    y = o[1] + t * d[..., 1]
    return np.where((t > T_MIN) & (np.abs(x) <= size[0]) & (np.abs(y) <= size[1]), t, np.inf)


INTERSECT = (intersect_box, intersect_cylinder, intersect_sphere, intersect_quad)


def local_normals(kind: np.ndarray, p: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Outward unit normals float [M, 3] at local surface points p [M, 3] of parts kind [M]."""
    n = np.zeros_like(p)
    rel = np.abs(p) / np.maximum(size, 1e-12)
    m = kind == BOX
    ax = np.argmax(rel[m], axis=1)
    nb = np.zeros((int(m.sum()), 3))
    nb[np.arange(len(ax)), ax] = np.sign(p[m, ax])
    n[m] = nb
    m = kind == CYLINDER
    radial = np.hypot(p[m, 0], p[m, 1]) / np.maximum(size[m, 0], 1e-12)
    cap = rel[m, 2] > radial
    nc = np.where(cap[:, None], np.stack([0 * radial, 0 * radial, np.sign(p[m, 2])], 1),
                  np.stack([p[m, 0], p[m, 1], 0 * radial], 1))
    n[m] = nc
    m = kind == SPHERE
    n[m] = p[m]
    n[kind == QUAD] = (0.0, 0.0, 1.0)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def surface_distance(parts: PartSet, points: np.ndarray, *, chunk: int = 4096) -> np.ndarray:
    """Unsigned distance float64 [M] from world points [M, 3] to the nearest part surface."""
    points = np.asarray(points, np.float64)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = np.einsum("pji,mpj->mpi", parts.R, points[s:s + chunk, None, :] - parts.center)
        sz = parts.size[None]
        q = np.abs(p) - sz
        box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
        rad = np.hypot(p[..., 0], p[..., 1])
        cq = np.stack([rad - sz[..., 0], np.abs(p[..., 2]) - sz[..., 2]], -1)
        cyl = np.linalg.norm(np.maximum(cq, 0), axis=-1) + np.minimum(cq.max(-1), 0)
        sph = np.linalg.norm(p, axis=-1) - sz[..., 0]
        quad = np.linalg.norm(np.stack([np.maximum(q[..., 0], 0), np.maximum(q[..., 1], 0),
                                        p[..., 2]], -1), axis=-1)
        dist = np.choose(parts.kind[None], [np.abs(box), np.abs(cyl), np.abs(sph), quad])
        out[s:s + chunk] = dist.min(axis=1)
    return out


# ---- meshes --------------------------------------------------------------------------------
def _cylinder_sections(r: float) -> int:
    return int(max(8, np.ceil(np.pi / np.arccos(1.0 - min(CHORD_TOL_M / r, 1.0)))))


def _icosphere_for(r: float) -> trimesh.Trimesh:
    for sub in range(1, 8):
        ico = trimesh.creation.icosphere(subdivisions=sub, radius=1.0)
        plane_dist = np.abs(np.einsum("fi,fi->f", ico.face_normals, ico.triangles[:, 0]))
        if (1.0 - plane_dist.min()) * r <= CHORD_TOL_M:
            break
    return trimesh.creation.icosphere(subdivisions=sub, radius=r)


def _grid_quad(sx: float, sy: float, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    nx = max(1, int(np.ceil(2 * sx / max_edge)))
    ny = max(1, int(np.ceil(2 * sy / max_edge)))
    gx, gy = np.meshgrid(np.linspace(-sx, sx, nx + 1), np.linspace(-sy, sy, ny + 1),
                         indexing="ij")
    verts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces


def _grid_box(size: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Six face grids (faces share no vertices), edges <= max_edge."""
    verts, faces, n = [], [], 0
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gv, gf = _grid_quad(size[u], size[v], max_edge)
        for sign in (-1.0, 1.0):
            p = np.zeros_like(gv)
            p[:, u], p[:, v], p[:, axis] = gv[:, 0], gv[:, 1], sign * size[axis]
            # keep the winding outward: flip when (u, v, axis) is a left-handed frame
            flip = (sign > 0) != ((axis - u) % 3 == 2)
            verts.append(p)
            faces.append((gf[:, ::-1] if flip else gf) + n)
            n += len(p)
    return np.concatenate(verts), np.concatenate(faces)


def _grid_cylinder(r: float, h: float, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Inscribed prism: side grid of sections x rings, caps as concentric rings."""
    sections = _cylinder_sections(r)
    sections = max(sections, int(np.ceil(2 * np.pi * r / max_edge)))
    ang = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    circle = np.stack([np.cos(ang), np.sin(ang)], 1)
    nz = max(1, int(np.ceil(2 * h / max_edge)))
    z = np.linspace(-h, h, nz + 1)
    side = np.concatenate([np.c_[r * circle, np.full(sections, zz)] for zz in z])
    k = np.arange(sections)
    a = (k[None, :] + sections * np.arange(nz)[:, None]).ravel()
    b = (((k + 1) % sections)[None, :] + sections * np.arange(nz)[:, None]).ravel()
    faces = [np.stack([a, b, b + sections], 1), np.stack([a, b + sections, a + sections], 1)]
    verts, n = [side], len(side)
    nr = max(1, int(np.ceil(r / max_edge)))
    for sign in (-1.0, 1.0):
        radii = r * np.arange(1, nr + 1) / nr
        ring = np.concatenate([[[0.0, 0.0, sign * h]]] +
                              [np.c_[rr * circle, np.full(sections, sign * h)] for rr in radii])
        i0 = 1 + sections * np.arange(nr)[:, None]  # first vertex of each ring
        cur, nxt = (i0 + k).ravel(), (i0 + (k + 1) % sections).ravel()
        fan = np.stack([np.zeros(sections, int), k + 1, (k + 1) % sections + 1], 1)
        quads = [np.stack([cur[:-sections], nxt[sections:], nxt[:-sections]], 1),
                 np.stack([cur[:-sections], cur[sections:], nxt[sections:]], 1)] if nr > 1 else []
        cap = np.concatenate([fan, *quads])
        faces.append((cap if sign > 0 else cap[:, ::-1]) + n)
        verts.append(ring)
        n += len(ring)
    return np.concatenate(verts), np.concatenate(faces)


def part_mesh(kind: int, size: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Local-frame (vertices float [V, 3], faces int [F, 3]) of one canonical part."""
    sx, sy, sz = (float(v) for v in size)
    if kind == QUAD:
        return _grid_quad(sx, sy, max_edge)
    if kind == BOX:
        return _grid_box(np.array([sx, sy, sz]), max_edge)
    if kind == CYLINDER:
        return _grid_cylinder(sx, sz, max_edge)
    m = _icosphere_for(sx)
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge, max_iter=12)
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * sx  # new midpoints back on the sphere
    return np.asarray(v), np.asarray(f)


def labelled_mesh(parts: PartSet, *, max_edge: float) -> trimesh.Trimesh:
    """World-frame mesh of all parts with int vertex_attributes 'semantic', 'instance' and
    'one_sided' (1 on solids, whose faces point outward and are seen from outside only; 0 on
    quads, sheets the renderer shows from either side whatever their winding)."""
    verts, faces, sem, inst, solid = [], [], [], [], []
    offset = 0
    cache: dict = {}
    for i in range(len(parts)):
        key = (int(parts.kind[i]), *np.round(parts.size[i], 9))
        if key not in cache:
            cache[key] = part_mesh(int(parts.kind[i]), parts.size[i], max_edge)
        v, f = cache[key]
        verts.append(parts.center[i] + v @ parts.R[i].T)
        faces.append(f + offset)
        sem.append(np.full(len(v), parts.semantic[i], np.int64))
        inst.append(np.full(len(v), parts.instance[i], np.int64))
        solid.append(np.full(len(v), int(parts.kind[i]) != QUAD, np.int64))
        offset += len(v)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False,
                           vertex_attributes={"semantic": np.concatenate(sem),
                                              "instance": np.concatenate(inst),
                                              "one_sided": np.concatenate(solid)})
