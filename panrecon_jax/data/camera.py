"""NumPy camera math shared by every stage (docs/conventions.md).

Conventions: OpenCV camera axes (x right, y down, z forward); `c2w` float [4, 4] maps
camera to world; `K` float [3, 3]; pixel (u, v) = (column, row) and integer coordinates are
pixel centres, so pixel [v, u] of a depth map holds the z-depth of the point
K^-1 [u, v, 1]^T * depth. Depth is z-depth in metres, 0 = no measurement.
"""

from __future__ import annotations

import numpy as np


def pixel_grid(height: int, width: int) -> np.ndarray:
    """float32 [H, W, 2] of (u, v) pixel-centre coordinates."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    return np.stack([u, v], axis=-1)


def camera_dirs(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """float [..., 3] camera-frame directions with z = 1 through pixels uv [..., 2]."""
    K = np.asarray(K, np.float64)
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * (uv[..., 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def backproject(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray,
                *, stride: int = 1) -> np.ndarray:
    """World points float64 [M, 3] of the valid (depth > 0) pixels, every `stride`-th pixel."""
    d = np.asarray(depth)[::stride, ::stride]
    h, w = d.shape
    uv = pixel_grid(h, w) * stride
    valid = np.isfinite(d) & (d > 0)
    pts_c = camera_dirs(K, uv[valid]) * d[valid][:, None]
    return pts_c @ np.asarray(c2w, np.float64)[:3, :3].T + np.asarray(c2w, np.float64)[:3, 3]


def world_to_camera(points: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Camera-frame points [N, 3] of world points [N, 3]."""
    c2w = np.asarray(c2w, np.float64)
    R, t = c2w[:3, :3], c2w[:3, 3]
    return (np.asarray(points, np.float64) - t) @ R


def project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray):
    """Pixels float [N, 2] and z-depths float [N] of world points [N, 3] (z <= 0: behind)."""
    pc = world_to_camera(points, c2w)
    z = pc[:, 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    uvw = pc @ np.asarray(K, np.float64).T
    return uvw[:, :2] / zs[:, None], z


def visible(points: np.ndarray, K: np.ndarray, c2w: np.ndarray, depth: np.ndarray,
            *, tol: float, fallback_depth: np.ndarray | None = None):
    """Which world points a frame sees: inside the image, in front, z within `tol` m of depth.

    Returns (mask bool [N], pixel index int [N] into the flattened image, -1 where unseen).
    Pixels without a measurement use `fallback_depth` (e.g. rendered depth) when given,
    else the point is not counted as seen.
    """
    h, w = depth.shape
    uv, z = project(points, K, c2w)
    u = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    v = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    pix = np.where(inside, v * w + u, 0)
    d = np.asarray(depth, np.float64).reshape(-1)[pix]
    if fallback_depth is not None:
        fb = np.asarray(fallback_depth, np.float64).reshape(-1)[pix]
        d = np.where(d > 0, d, fb)
    seen = inside & (d > 0) & (np.abs(z - d) <= tol)
    return seen, np.where(seen, pix, -1)


def up_from_cameras(c2w: np.ndarray, *, snap_deg: float = 10.0) -> np.ndarray:
    """float [3] world up from OpenCV poses c2w [N, 4, 4]: the mean camera -y axis.

    Within snap_deg of a world axis it snaps to that axis: scans are mostly axis-aligned
    (z-up ScanNet, KITTI-360) and cameras tilt, so the mean is a few degrees off.
    """
    c2w = np.asarray(c2w, np.float64)
    up = -c2w[:, :3, 1].mean(0)
    norm = np.linalg.norm(up)
    if not np.isfinite(norm) or norm < 1e-6:
        raise ValueError("up_from_cameras: camera up axes cancel out; pass `up` explicitly")
    up = up / norm
    axis = np.zeros(3)
    axis[np.argmax(np.abs(up))] = np.sign(up[np.argmax(np.abs(up))])
    if np.degrees(np.arccos(np.clip(up @ axis, -1.0, 1.0))) <= snap_deg:
        return axis
    return up
