"""Renders rgb, z-depth, semantic and instance frames of a `PartSet` by analytic ray casting.

Per frame: rays through the pixel centres (`camera.camera_dirs`, z = 1 so t is z-depth), one
origin; each part is intersected only with the rays inside its projected bounding rectangle
(a loop over parts, vectorised over pixels), nearest hit wins. Shading is Lambert from two
fixed directional lights plus ambient (view independent, so colours agree across frames);
albedo is a procedural texture of the hit point in the part's local frame.
Images: rgb uint8 [H, W, 3]; depth float32 [H, W] metres (0 = no hit or beyond `max_depth`);
semantic, instance uint16 [H, W] (0 = void / none).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from panrecon_jax.data import camera
from panrecon_jax.data import primitives as prim
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene
from panrecon_jax.streaming import threaded_map

NEAR_M = 0.02  # parts wholly nearer than this plane (camera z) are skipped
LIGHTS = ((np.array([0.35, 0.55, 1.0]), 0.55), (np.array([-0.7, -0.35, 0.45]), 0.3))
AMBIENT = 0.3


@dataclasses.dataclass(frozen=True)
class Frame:
    """One rendered view (shapes in the module docstring)."""

    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray


def intrinsics_from_fov(height: int, width: int, fov_deg: float) -> np.ndarray:
    """K float64 [3, 3] with horizontal field of view `fov_deg`, square pixels, centred."""
    if not 1.0 < fov_deg < 179.0:
        raise ValueError(f"data.synthetic.fov_deg must be in (1, 179) degrees, got {fov_deg}")
    f = (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world float64 [4, 4] at `eye` looking at `target` (world z up)."""
    eye = np.asarray(eye, np.float64)
    fwd = np.asarray(target, np.float64) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"look_at: view direction {fwd} is parallel to up {up}")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, fwd], axis=1)
    c2w[:3, 3] = eye
    return c2w


def _pixel_rects(parts: prim.PartSet, K: np.ndarray, c2w: np.ndarray, height: int,
                 width: int) -> np.ndarray:
    """int [P, 4] (v0, v1, u0, u1) image rectangles that may see each part; v0 = v1: culled."""
    corners = parts.corners().reshape(-1, 3)
    pc = camera.world_to_camera(corners, c2w).reshape(len(parts), 8, 3)
    z = pc[..., 2]
    uv = (pc @ K.T)[..., :2] / np.maximum(z, 1e-9)[..., None]
    behind = (z < NEAR_M).all(1)
    straddle = (z < NEAR_M).any(1) & ~behind
    u0 = np.floor(uv[..., 0].min(1)) - 1
    u1 = np.ceil(uv[..., 0].max(1)) + 2
    v0 = np.floor(uv[..., 1].min(1)) - 1
    v1 = np.ceil(uv[..., 1].max(1)) + 2
    rect = np.stack([v0, v1, u0, u1], 1)
    rect = np.where(straddle[:, None], [0, height, 0, width], rect)
    rect = np.clip(rect, 0, [height, height, width, width]).astype(np.int64)
    rect[behind] = 0
    empty = (rect[:, 1] <= rect[:, 0]) | (rect[:, 3] <= rect[:, 2])
    rect[empty] = 0
    return rect


def cast(parts: prim.PartSet, K: np.ndarray, c2w: np.ndarray, height: int, width: int):
    """Nearest hit per pixel: (t float64 [H, W] z-depth, inf = miss; part int32 [H, W], -1)."""
    dirs = camera.camera_dirs(K, camera.pixel_grid(height, width)) @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    t_best = np.full((height, width), np.inf)
    part = np.full((height, width), -1, np.int32)
    rects = _pixel_rects(parts, K, c2w, height, width)
    for i in np.flatnonzero(rects[:, 1] > rects[:, 0]):
        v0, v1, u0, u1 = rects[i]
        o_l = parts.R[i].T @ (origin - parts.center[i])
        d_l = dirs[v0:v1, u0:u1] @ parts.R[i]
        t = prim.INTERSECT[parts.kind[i]](o_l, d_l, parts.size[i])
        view = t_best[v0:v1, u0:u1]
        closer = t < view
        view[closer] = t[closer]
        part[v0:v1, u0:u1][closer] = i
    return t_best, part, dirs


_PRIMES = (np.uint32(73856093), np.uint32(19349663), np.uint32(83492791))


def _mix01(h: np.ndarray) -> np.ndarray:
    """uint32 [M] -> float32 [M] in [0, 1): an integer finaliser (xor-shift-multiply)."""
    h = h ^ (h >> np.uint32(16))
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(p: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Smooth noise float32 [M] in [0, 1] at points p [M, 3] (lattice units), seeds [M]."""
    base = np.floor(p)
    f = (p - base).astype(np.float32)
    w = f * f * (3.0 - 2.0 * f)
    b = base.astype(np.int64).astype(np.uint32)  # wraps modulo 2^32, as the hash wants
    s = seed.astype(np.uint32) * np.uint32(2654435761)
    terms = [[(b[:, a] + np.uint32(o)) * _PRIMES[a] for o in (0, 1)] for a in range(3)]
    out = np.zeros(len(p), np.float32)
    for oz in (0, 1):
        wz = w[:, 2] if oz else 1.0 - w[:, 2]
        for oy in (0, 1):
            wy = w[:, 1] if oy else 1.0 - w[:, 1]
            hyz = terms[1][oy] ^ terms[2][oz] ^ s
            h0, h1 = _mix01(terms[0][0] ^ hyz), _mix01(terms[0][1] ^ hyz)
            out += (wz * wy) * (h0 + w[:, 0] * (h1 - h0))
    return out


def albedo(parts: prim.PartSet, idx: np.ndarray, p_local: np.ndarray) -> np.ndarray:
    """float32 [M, 3] texture colour of parts idx [M] at local points p_local [M, 3] metres."""
    q = p_local / parts.tex_scale[idx, None]
    tex = parts.texture[idx]
    mix = np.zeros(len(idx))
    m = tex == prim.CHECKER
    mix[m] = np.floor(q[m] + 1e-6).sum(1) % 2
    m = tex == prim.STRIPES
    mix[m] = np.floor(q[m, 0] + 0.5 * q[m, 2] + 1e-6) % 2
    m = tex == prim.NOISE
    seed = parts.tex_seed[idx[m]]
    mix[m] = np.clip(0.65 * value_noise(q[m], seed) + 0.35 * value_noise(2.7 * q[m], seed + 7)
                     - 0.1, 0.0, 1.0) * 1.25
    mix = np.clip(mix, 0.0, 1.0)[:, None]
    return (parts.color_a[idx] * (1.0 - mix) + parts.color_b[idx] * mix).astype(np.float32)


def shade(normals: np.ndarray, view_dirs: np.ndarray) -> np.ndarray:
    """Lambert factor float [M] for world normals [M, 3] turned to face the viewer."""
    facing = np.where((np.einsum("mi,mi->m", normals, view_dirs) > 0)[:, None], -normals, normals)
    out = np.full(len(normals), AMBIENT)
    for direction, strength in LIGHTS:
        out += strength * np.clip(facing @ (direction / np.linalg.norm(direction)), 0.0, None)
    return out


def sky(view_dirs: np.ndarray) -> np.ndarray:
    """float32 [M, 3] colour of rays that hit nothing: a vertical gradient."""
    elev = view_dirs[:, 2] / np.linalg.norm(view_dirs, axis=1)
    k = np.clip(elev, 0.0, 1.0)[:, None] ** 0.5
    return (np.array([0.82, 0.87, 0.93]) * (1 - k) + np.array([0.35, 0.55, 0.85]) * k
            ).astype(np.float32)


def render_frame(parts: prim.PartSet, K: np.ndarray, c2w: np.ndarray, height: int, width: int,
                 *, max_depth: float = np.inf) -> Frame:
    """Render one view; pixels whose z-depth exceeds `max_depth` keep colour and labels."""
    t, part, dirs = cast(parts, np.asarray(K, np.float64), np.asarray(c2w, np.float64),
                         height, width)
    hit = part >= 0
    idx = part[hit]
    d = dirs[hit]
    p_world = c2w[:3, 3] + t[hit][:, None] * d
    p_local = np.einsum("mji,mj->mi", parts.R[idx], p_world - parts.center[idx])
    n_world = np.einsum("mij,mj->mi", parts.R[idx],
                        prim.local_normals(parts.kind[idx], p_local, parts.size[idx]))
    rgb = np.empty((height, width, 3), np.float32)
    rgb[hit] = albedo(parts, idx, p_local) * shade(n_world, d)[:, None]
    rgb[~hit] = sky(dirs[~hit])
    depth = np.where(hit & (t <= max_depth), t, 0.0).astype(np.float32)
    semantic = np.zeros((height, width), np.uint16)
    instance = np.zeros((height, width), np.uint16)
    semantic[hit] = parts.semantic[idx]
    instance[hit] = parts.instance[idx]
    rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return Frame(rgb8, depth, semantic, instance)


def lidar_mask(K: np.ndarray, c2w: np.ndarray, height: int, width: int, *,
               elevations_deg: np.ndarray, azimuth_step_deg: float) -> np.ndarray:
    """bool [H, W]: the pixels nearest to the beams of a spinning LiDAR at the camera centre.

    Beams at the given elevations (in the level, world-z-up frame) and every
    `azimuth_step_deg` of azimuth; each beam marks the pixel whose ray is closest in angle
    (if within about one pixel), as projected Velodyne scans do in KITTI-360's images.
    """
    dirs = camera.camera_dirs(K, camera.pixel_grid(height, width)) @ c2w[:3, :3].T
    dirs = dirs.reshape(-1, 3)
    elev = np.degrees(np.arctan2(dirs[:, 2], np.hypot(dirs[:, 0], dirs[:, 1])))
    azim = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0]))
    elevations_deg = np.sort(np.asarray(elevations_deg, np.float64))
    ring = np.clip(np.searchsorted(elevations_deg, elev), 1, len(elevations_deg) - 1)
    lo, hi = elevations_deg[ring - 1], elevations_deg[ring]
    ring = np.where(elev - lo < hi - elev, ring - 1, ring)
    beam_az = np.round(azim / azimuth_step_deg)
    d_el = elev - elevations_deg[ring]
    d_az = (azim - beam_az * azimuth_step_deg) * np.cos(np.radians(elev))
    dist = np.hypot(d_el, d_az)
    pix_deg = np.degrees(1.0 / K[0, 0])  # about one pixel at the image centre
    beam = ring.astype(np.int64) * 100_000 + (beam_az.astype(np.int64) + 50_000)
    order = np.lexsort((dist, beam))
    first = np.ones(len(order), bool)
    first[1:] = beam[order][1:] != beam[order][:-1]
    winners = order[first]
    winners = winners[dist[winners] <= pix_deg]
    mask = np.zeros(height * width, bool)
    mask[winners] = True
    return mask.reshape(height, width)


def render_frames(parts: prim.PartSet, K: np.ndarray, c2w: np.ndarray, height: int,
                  width: int, *, max_depth: float = np.inf) -> dict[str, np.ndarray]:
    """Stacks rgb [N, H, W, 3], depth, semantic, instance [N, H, W] for c2w poses [N, 4, 4]."""
    n = len(c2w)
    out = {"rgb": np.empty((n, height, width, 3), np.uint8),
           "depth": np.empty((n, height, width), np.float32),
           "semantic": np.empty((n, height, width), np.uint16),
           "instance": np.empty((n, height, width), np.uint16)}

    frames = threaded_map(lambda i: render_frame(parts, K, c2w[i], height, width,
                                                 max_depth=max_depth), n)
    for i, frame in enumerate(frames):
        for key in out:
            out[key][i] = getattr(frame, key)
    return out


def check_camera_clearance(parts: prim.PartSet, c2w: np.ndarray, margin_m: float,
                           generator: str, seed: int, what: str) -> None:
    """Refuse camera centres (c2w [N, 4, 4]) within `margin_m` of a part's box: a generator bug."""
    bad = np.flatnonzero(parts.inside_aabbs(c2w[:, :3, 3], margin=margin_m))
    if bad.size:
        raise ValueError(f"{generator} generator (seed {seed}): {what} cameras "
                         f"{bad[:10].tolist()} are within {margin_m} m of an object")


def rendered_scene(frames: dict[str, np.ndarray], K: np.ndarray, c2w: np.ndarray, *,
                   frame_prefix: str, classes: ClassRegistry, gt_mesh, name: str,
                   outdoor: bool, source: str, offpath: Scene | None = None) -> Scene:
    """Scene of `render_frames` output for c2w [N, 4, 4], frames named `{frame_prefix}-000000`.."""
    return Scene(rgb=frames["rgb"], depth=frames["depth"], K=K, c2w=c2w,
                 names=[f"{frame_prefix}-{i:06d}" for i in range(len(c2w))], classes=classes,
                 semantic=frames["semantic"], instance=frames["instance"], gt_mesh=gt_mesh,
                 name=name, outdoor=outdoor, source=source, offpath=offpath)


def generated_scene(parts: prim.PartSet, K: np.ndarray, c2w: np.ndarray,
                    c2w_off: np.ndarray | None, render, *, clearance_m: float, generator: str,
                    seed: int, classes: ClassRegistry, gt_mesh, outdoor: bool,
                    source: str) -> Scene:
    """A generator's Scene: training views c2w [N, 4, 4] and off-path views [M, 4, 4] or None,
    both checked for camera clearance and drawn by render(parts, K, c2w) -> frames."""
    name = f"synthetic_{generator}"
    check_camera_clearance(parts, c2w, clearance_m, generator, seed, "training")
    frames = render(parts, K, c2w)
    offpath = None
    if c2w_off is not None:
        check_camera_clearance(parts, c2w_off, clearance_m, generator, seed, "off-path")
        offpath = rendered_scene(render(parts, K, c2w_off), K, c2w_off, frame_prefix="offpath",
                                 classes=classes, gt_mesh=gt_mesh, name=f"{name}/offpath",
                                 outdoor=outdoor, source=source)
    return rendered_scene(frames, K, c2w, frame_prefix="frame", classes=classes,
                          gt_mesh=gt_mesh, name=name, outdoor=outdoor, source=source,
                          offpath=offpath)
