"""Hand-made scenes for the association tests: boxes on a floor, exact depth and GT masks.

Built from the analytic parts of panrecon_jax.data.primitives (ray cast + inscribed mesh), so
depth and mesh agree; per-frame labels are the GT maps with random per-frame ids, and edits
(merge two objects, change a class) where a test needs them.
"""

from __future__ import annotations

import numpy as np

from panrecon_jax.data import camera
from panrecon_jax.data import primitives as prim
from panrecon_jax.data import raycast
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.perception.labels import FrameLabels

CLASSES = ClassRegistry.from_specs([
    "wall|wall|stuff", "floor|floor|stuff", "chair|chair|thing", "table|table|thing",
    "box|box|thing"])
WALL, FLOOR, CHAIR, TABLE, BOX = 1, 2, 3, 4, 5
H, W = 60, 80


def box_parts(centers, halves, classes) -> list[prim.Part]:
    """A 3 m floor (instance 0) and one box per centre (instances 1..n)."""
    parts = [prim.Part(kind=prim.QUAD, center=(0.0, 0.0, 0.0), size=(1.5, 1.5, 0.0),
                       semantic=FLOOR, instance=0)]
    for i, (c, h, k) in enumerate(zip(centers, halves, classes)):
        parts.append(prim.Part(kind=prim.BOX, center=tuple(c), size=tuple(h), semantic=k,
                               instance=i + 1))
    return parts


def orbit(n: int, *, radius=2.2, height=1.4, start_deg=0.0, span_deg=120.0,
          target=(0.0, 0.0, 0.2)) -> np.ndarray:
    """c2w float64 [n, 4, 4] on a circular arc looking at `target`."""
    ang = np.radians(start_deg + np.linspace(0.0, span_deg, n))
    eyes = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, height)], 1)
    return np.stack([raycast.look_at(e, target) for e in eyes])


def render(parts, c2w):
    """(mesh, K [n, 3, 3], depth [n, H, W], GT semantic, GT instance [n, H, W])."""
    ps = prim.PartSet.pack(parts)
    K = raycast.intrinsics_from_fov(H, W, 60.0)
    frames = raycast.render_frames(ps, K, c2w, H, W)
    mesh = prim.labelled_mesh(ps, max_edge=0.04)
    return (mesh, np.repeat(K[None], len(c2w), 0), frames["depth"], frames["semantic"],
            frames["instance"])


def chair_beside_table(num_views: int):
    """(mesh, K, c2w, depth, GT instance [n, H, W], per-frame GT labels) of a chair beside a
    table seen along an orbit of num_views cameras (random per-frame ids, seed 0)."""
    parts = box_parts([(-0.3, 0.0, 0.2), (0.3, 0.0, 0.2)], [(0.25, 0.25, 0.2)] * 2,
                      [CHAIR, TABLE])
    c2w = orbit(num_views)
    mesh, K, depth, sem, inst = render(parts, c2w)
    return mesh, K, c2w, depth, inst, gt_labels(sem, inst, np.random.default_rng(0))


def seen_once(mesh, K, c2w, depth, tol=0.05) -> np.ndarray:
    """bool [V]: vertices some frame sees (a box's bottom face on the floor is never seen)."""
    seen = np.zeros(len(mesh.vertices), bool)
    for f in range(len(c2w)):
        seen |= camera.visible(np.asarray(mesh.vertices), K[f], c2w[f], depth[f], tol=tol)[0]
    return seen


def gt_labels(semantic, instance, rng: np.random.Generator, *, merge=None,
              relabel=None) -> list[FrameLabels]:
    """Per-frame FrameLabels from GT maps with random per-frame ids.

    merge: {frame: (a, b)} GT instance b is drawn inside a's mask in that frame;
    relabel: {frame: (a, class)} GT instance a gets that class in that frame.
    """
    out = []
    for f in range(semantic.shape[0]):
        inst = instance[f].astype(np.int64).copy()
        sem = semantic[f].astype(np.int64).copy()
        if merge and f in merge:
            a, b = merge[f]
            inst[inst == b] = a
        ids = np.unique(inst[inst > 0])
        perm = rng.permutation(ids.size) + 1  # random per-frame ids 1..M
        lut = np.zeros(int(inst.max()) + 1, np.int64)
        lut[ids] = perm
        cls = np.zeros(ids.size + 1, np.int32)
        for gid, local in zip(ids, perm):
            cls[local] = sem[inst == gid][0]
            if relabel and f in relabel and relabel[f][0] == gid:
                cls[local] = relabel[f][1]
        local_map = lut[inst]
        sem = np.where(local_map > 0, cls[local_map], sem)
        score = np.where(np.arange(ids.size + 1) > 0, 0.9, 0.0).astype(np.float32)
        out.append(FrameLabels(semantic=sem, instance=local_map, instance_class=cls,
                               instance_score=score))
    return out
