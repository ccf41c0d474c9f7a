"""Labelled views of a trained field: per-vertex labels and colours, label images, renders.

Where the panoptic field meets its outputs: the export mesh gets a class, an instance and a
colour per vertex from the heads queried at the vertex; test views are volume-rendered (as in
training) for evaluation; novel views are sphere-traced (optimistix-refined) for export.
Instance ids are the argmax over instance slots (slot 0 = none); pixels or vertices whose
class is stuff (or unknown) get instance 0, so panoptic = semantic * 1000 + instance holds.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.data import camera
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.field import model
from panrecon_jax.field.model import FieldSpec
from panrecon_jax.geometry.surface import trace_surface


def panoptic_from_probs(semantic: np.ndarray, instance: np.ndarray | None,
                        thing_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(semantic id int32 [...], instance id int32 [...]) from class / slot scores [..., C+1] / [..., I]."""
    sem = np.argmax(semantic, axis=-1).astype(np.int32)
    if instance is None:
        return sem, np.zeros_like(sem)
    ins = np.argmax(instance, axis=-1).astype(np.int32)
    ins = np.where(np.asarray(thing_mask, bool)[sem], ins, 0)
    return sem, ins.astype(np.int32)


@functools.lru_cache(maxsize=8)
def _point_heads(spec: FieldSpec, labels: bool, dirs_from_grad: bool):
    def run(params, x_n, dirs_n):
        if dirs_from_grad:  # look at the surface from outside: against the SDF gradient
            dirs_n = -model.sdf_and_grad(params, x_n, spec)[1]
        q = model.query(params, x_n, dirs_n, spec, labels=labels)
        keys = ("rgb", "grad") + (("semantic_logits", "instance_logits") if labels else ())
        return {k: q[k] for k in keys}

    return jax.jit(run)


def query_points(params: dict, points: np.ndarray, norm: SceneNorm, field_cfg, *,
                 view_dirs: np.ndarray | None = None, labels: bool = True,
                 chunk: int = 32768) -> dict[str, np.ndarray]:
    """Heads at world points float [P, 3] m, in fixed chunks: rgb [P, 3], grad, logits.

    view_dirs: world directions [P, 3] the points are seen along (default: against the SDF
    gradient, i.e. looking at the surface from outside).
    """
    spec = FieldSpec.from_config(field_cfg)
    fn = _point_heads(spec, bool(labels), view_dirs is None)
    x_n = norm.to_normalized(np.asarray(points, np.float64)).astype(np.float32)
    n = len(x_n)
    pad = (-n) % chunk
    x_pad = np.concatenate([x_n, np.zeros((pad, 3), np.float32)])
    d_pad = x_pad if view_dirs is None else np.concatenate(
        [np.asarray(view_dirs, np.float32), np.ones((pad, 3), np.float32)])
    parts = [jax.device_get(fn(params, jnp.asarray(x_pad[i:i + chunk]),
                               jnp.asarray(d_pad[i:i + chunk])))
             for i in range(0, n + pad, chunk)]
    return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}


def vertex_labels(params: dict, vertices: np.ndarray, norm: SceneNorm, field_cfg,
                  thing_mask: np.ndarray, *, chunk: int = 32768) -> dict[str, np.ndarray]:
    """Per-vertex 'semantic', 'instance' int32 [V] and 'rgb' uint8 [V, 3] of a labelled field."""
    q = query_points(params, vertices, norm, field_cfg, labels=True, chunk=chunk)
    sem, ins = panoptic_from_probs(q["semantic_logits"], q["instance_logits"], thing_mask)
    rgb = np.clip(np.round(q["rgb"] * 255), 0, 255).astype(np.uint8)
    return {"semantic": sem, "instance": ins, "rgb": rgb}


def label_images(params: dict, K: np.ndarray, c2w: np.ndarray, height: int, width: int,
                 norm: SceneNorm, field_cfg, thing_mask: np.ndarray, *,
                 chunk: int = 4096) -> dict[str, np.ndarray]:
    """Volume-rendered view (as trained): rgb [H, W, 3], depth [H, W] m, semantic, instance."""
    out = model.render_image(params, K, c2w, height, width, norm, field_cfg,
                             labels=model.has_labels(params), chunk=chunk)
    res = {"rgb": np.clip(out["rgb"], 0, 1), "depth": out["depth"]}
    if "semantic" in out:
        res["semantic"], res["instance"] = panoptic_from_probs(out["semantic"], out["instance"],
                                                               thing_mask)
    return res


@functools.lru_cache(maxsize=8)
def _tracer(spec: FieldSpec, n_steps: int):
    def run(params, origins, dirs, near, far):
        hits = trace_surface(lambda x: model.sdf(params, x, spec), origins, dirs, near=near,
                             far=far, n_steps=n_steps)
        return hits.t, hits.hit, hits.points

    return jax.jit(run)


def surface_render_fn(params: dict, norm: SceneNorm, field_cfg, thing_mask: np.ndarray, *,
                      near_m: float = 0.05, n_steps: int = 96, chunk: int = 8192):
    """render_fn(K, c2w, H, W) for export: sphere-traced surface, heads queried at the hit.

    Depth is z-depth in metres (0 where no surface within the scene box); labels need a
    labelled field (stage 2), otherwise only rgb and depth are returned.
    """
    spec = FieldSpec.from_config(field_cfg)
    tracer = _tracer(spec, n_steps)
    labels = model.has_labels(params)

    def render(K, c2w, height, width):
        uv = camera.pixel_grid(height, width).reshape(-1, 2)
        d_world = camera.camera_dirs(K, uv) @ np.asarray(c2w, np.float64)[:3, :3].T
        origin = (np.asarray(c2w, np.float64)[:3, 3] - norm.center) / norm.scale
        n = len(uv)
        pad = (-n) % chunk
        dirs = np.concatenate([d_world / norm.scale, np.tile(d_world[:1] / norm.scale, (pad, 1))])
        far = _box_exit(origin, dirs)
        ts, hits, pts = [], [], []
        for i in range(0, n + pad, chunk):
            o = jnp.broadcast_to(jnp.asarray(origin, jnp.float32), (chunk, 3))
            t, hit, p = tracer(params, o, jnp.asarray(dirs[i:i + chunk], jnp.float32),
                               jnp.float32(near_m), jnp.asarray(far[i:i + chunk], jnp.float32))
            ts.append(np.asarray(t)); hits.append(np.asarray(hit)); pts.append(np.asarray(p))
        t, hit, p = (np.concatenate(a)[:n] for a in (ts, hits, pts))
        world = norm.to_world(p[hit])
        q = query_points(params, world, norm, spec, view_dirs=d_world[hit], labels=labels)
        rgb = np.zeros((n, 3), np.float32)
        rgb[hit] = q["rgb"]
        out = {"rgb": rgb.reshape(height, width, 3),
               "depth": np.where(hit, t, 0.0).astype(np.float32).reshape(height, width)}
        if labels:
            sem, ins = panoptic_from_probs(q["semantic_logits"], q["instance_logits"], thing_mask)
            s_img, i_img = np.zeros(n, np.int32), np.zeros(n, np.int32)
            s_img[hit], i_img[hit] = sem, ins
            out["semantic"], out["instance"] = s_img.reshape(height, width), i_img.reshape(height, width)
        return out

    return render


def _box_exit(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """t [R] where rays from origin [3] along dirs [R, 3] leave the [-1, 1]^3 box."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(dirs) > 1e-12, dirs, 1e-12)
    t_hi = np.maximum((1.0 - origin) * inv, (-1.0 - origin) * inv)
    return np.clip(t_hi.min(axis=1), 1e-3, None)
