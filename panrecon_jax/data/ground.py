"""The ground plane under posed depth frames: the SDF prior of outdoor scenes.

A room's cameras sit inside a sphere that starts as free space (field.sphere_inside_out); a
street's cameras spread along a 100 m path that no sphere in the [-1, 1]^3 box holds without
putting half of them inside solid matter tens of metres from any surface. The road under a
driving camera is the one surface every frame sees, so field.sdf_init = "ground_plane"
starts the SDF as the half-space above it, estimated here from the depth.
"""

from __future__ import annotations

import numpy as np

from panrecon_jax.data.camera import backproject


def up_direction(c2w: np.ndarray) -> np.ndarray:
    """float64 [3] unit world "up": the mean of the cameras' -y axes (OpenCV y points down).

    c2w: float [N, 4, 4]. Holds for level cameras (driving rigs, handheld walkthroughs).
    """
    up = -np.asarray(c2w, np.float64)[:, :3, 1].mean(axis=0)
    norm = np.linalg.norm(up)
    if norm < 0.5:
        raise ValueError("camera y axes disagree (mean |-y| = %.2f): the rig is not level "
                         "enough to infer 'up'; set field.ground_plane explicitly" % norm)
    return up / norm


def estimate_ground_plane(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, *,
                          stride: int = 8, inlier_m: float = 0.05, max_tilt_deg: float = 25.0,
                          trials: int = 256, seed: int = 0) -> tuple[float, ...]:
    """(n_x, n_y, n_z, h) in world metres: the plane n . p = h of the road (or floor).

    depth: float [N, H, W] z-depth metres (0 = none); K [N, 3, 3]; c2w [N, 4, 4]. RANSAC over
    the back-projected points for the plane within `max_tilt_deg` of `up_direction` that the
    most points lie on (within `inlier_m`), then least squares on its inliers. The cameras'
    own -y is no substitute: a rig pitched 2 degrees tilts it 5 m over a 150 m drive.
    """
    return fit_ground_plane(ground_points(depth, K, c2w, stride=stride), c2w,
                            inlier_m=inlier_m, max_tilt_deg=max_tilt_deg, trials=trials,
                            seed=seed)


def ground_points(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, *,
                  stride: int = 8) -> np.ndarray:
    """float64 [M, 3] world points of every stride-th pixel with depth, frame after frame
    (estimate_ground_plane's input; a multi-host run gathers its processes' in frame order)."""
    pts = [backproject(d, k, c, stride=stride) for d, k, c in zip(depth, K, c2w)]
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def fit_ground_plane(pts: np.ndarray, c2w: np.ndarray, *, inlier_m: float = 0.05,
                     max_tilt_deg: float = 25.0, trials: int = 256,
                     seed: int = 0) -> tuple[float, ...]:
    """estimate_ground_plane of the ground_points pts float [M, 3] m (c2w [N, 4, 4]: up)."""
    up = up_direction(c2w)
    if len(pts) < 100:
        raise ValueError(f"only {len(pts)} depth points to estimate the ground plane from "
                         "(need >= 100); set field.ground_plane explicitly")
    rng = np.random.default_rng(seed)
    if len(pts) > 50_000:
        pts = pts[rng.choice(len(pts), 50_000, replace=False)]
    tri = pts[rng.integers(0, len(pts), (trials, 3))]  # [T, 3 corners, 3]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n *= np.where(n @ up < 0, -1.0, 1.0)[:, None]
    h = np.einsum("tk,tk->t", n, tri[:, 0])
    level = n @ up >= np.cos(np.radians(max_tilt_deg))
    if not level.any():
        raise ValueError("no level plane in the depth points; set field.ground_plane explicitly")
    n, h = n[level], h[level]
    p32 = pts.astype(np.float32)
    count = np.concatenate([(np.abs(p32 @ n[i:i + 32].T.astype(np.float32) - h[None, i:i + 32])
                             < inlier_m).sum(axis=0) for i in range(0, len(n), 32)])
    best = int(np.argmax(count))
    on = pts[np.abs(pts @ n[best] - h[best]) < inlier_m]
    centroid = on.mean(axis=0)
    normal = np.linalg.svd(on - centroid, full_matrices=False)[2][-1]
    normal *= 1.0 if normal @ up >= 0 else -1.0
    height = float(normal @ centroid)
    cams = np.asarray(c2w, np.float64)[:, :3, 3]
    if np.median(cams @ normal - height) <= 0:
        raise ValueError("the estimated ground plane lies above the cameras; set "
                         "field.ground_plane explicitly")
    return (*normal.tolist(), height)


def plane_to_normalized(plane_m: tuple[float, ...], center: np.ndarray,
                        scale: float) -> tuple[float, float, float, float]:
    """The world plane n . p = h as n . x_n = d in the field's x_n = (p - center) / scale."""
    n = np.asarray(plane_m[:3], np.float64)
    n_len = np.linalg.norm(n)
    if len(plane_m) != 4 or n_len < 1e-9:
        raise ValueError(f"field.ground_plane must be (n_x, n_y, n_z, height_m) with n != 0, "
                         f"got {tuple(plane_m)}")
    n, h = n / n_len, float(plane_m[3]) / n_len
    return (*n.tolist(), float((h - n @ np.asarray(center, np.float64)) / scale))
