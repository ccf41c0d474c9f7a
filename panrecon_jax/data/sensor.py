"""Simulated sensor error for the synthetic scenes: what a real RGB-D rig and SLAM would give.

`apply_sensor(scene, cfg, seed=..., lidar=...)` takes a clean rendered Scene and returns the
Scene the method sees: noisy, holed depth, noisy / blurred / re-exposed RGB and drifted
poses in `depth`, `rgb`, `c2w`; the exact depth and poses move to `gt_depth` / `gt_c2w`,
which only evaluation reads (docs/conventions.md). Labels and the GT mesh stay exact.

Depth, depth camera (room, and the dense street): Kinect-like axial noise
sigma_z(z) = a + b (z - z0)^2 metres (Nguyen, Izadi, Lovell 2012), disparity quantisation
(z step = q z^2 / (f B) for the sensor's native focal f px and baseline B m), dropout at
grazing angles (angle between the ray and the normal estimated from the depth map), at
depth discontinuities (no flying pixels), in blobs on dark surfaces, and outside the range
[depth_min_m, depth_max_m]. Depth, LiDAR (the sparse street): range noise of
`lidar_sigma_m` along the ray plus the dark-surface (weak return) dropout; the dense
street uses the LiDAR range noise with the depth camera's dropouts but no range limit
beyond the generator's.

RGB: linear motion blur along the image motion towards the neighbouring frames, a smooth
per-frame exposure gain and white balance, shot (Poisson, as Gaussian) and read noise in
electrons, then uint8.

Poses: a smooth random walk (AR(1)-filtered increments, summed) in world translation and
in rotation about each camera centre, zero at frame 0, scaled so that the RMS drift at the
last frame is `drift_trans_m` / `drift_rot_deg`.

Off-path views (`scene.offpath`) are evaluation-only and stay exact (rgb, depth, poses):
they are rendered by the method at their exact pose, which is in the method's frame up to
the drift; the drift is anchored at frame 0 and small (cm, tenths of a degree), so that
error is part of what the benchmark measures, as with a real SLAM trajectory.
Everything is drawn from np.random.default_rng([seed, k]) with one k per component.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from scipy import ndimage, special
from scipy.spatial.transform import Rotation

from panrecon_jax.data import camera
from panrecon_jax.data.scene import Scene

SENSOR_MODES = ("realistic", "clean")
_DEPTH_STREAM, _RGB_STREAM, _POSE_STREAM = 1, 2, 3  # rng stream ids k of [seed, k]


# ---- depth ------------------------------------------------------------------------------
def kinect_sigma(z: np.ndarray, a: float, b: float, z0: float) -> np.ndarray:
    """Axial noise std (m) at z-depth z (m): a + b (z - z0)^2 (Nguyen et al. 2012)."""
    return a + b * (np.asarray(z, np.float64) - z0) ** 2


def quantise_disparity(z: np.ndarray, step_px: float, focal_px: float,
                       baseline_m: float) -> np.ndarray:
    """z-depth (m) rounded to the depth of the nearest disparity level (0 stays 0)."""
    z = np.asarray(z, np.float64)
    if step_px <= 0:
        return z
    fb = focal_px * baseline_m
    disp = np.round(fb / np.where(z > 0, z, np.inf) / step_px) * step_px
    return np.where((z > 0) & (disp > 0), fb / np.where(disp > 0, disp, 1.0), 0.0)


def depth_normals_cos(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """|cos| of the angle between each pixel's ray and its surface normal, float [H, W].

    Normals are the cross product of the depth map's back-projected central differences;
    pixels without depth (or with a missing neighbour) get 1 (no grazing evidence)."""
    h, w = depth.shape
    rays = camera.camera_dirs(K, camera.pixel_grid(h, w).astype(np.float64))
    pts = rays * depth[..., None]
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    n = np.cross(du, dv)
    norm_n = np.linalg.norm(n, axis=-1)
    cos = np.abs(np.einsum("hwi,hwi->hw", n, rays)) / np.maximum(
        norm_n * np.linalg.norm(rays, axis=-1), 1e-12)
    valid = depth > 0
    full = ndimage.minimum_filter(valid.astype(np.uint8), size=3, mode="nearest") > 0
    return np.where(full & (norm_n > 0), cos, 1.0)


def depth_edges(depth: np.ndarray, K: np.ndarray, edge_deg: float) -> np.ndarray:
    """bool [H, W]: valid pixels next to a depth jump steeper than a surface at edge_deg.

    A plane at angle a to the ray changes z-depth by about z tan(a) / f per pixel, so a
    3x3 window (2 px across) spanning more than 2 z tan(edge_deg) / f holds a discontinuity
    at any image resolution."""
    valid = depth > 0
    hi = ndimage.maximum_filter(np.where(valid, depth, 0.0), size=3, mode="nearest")
    lo = ndimage.minimum_filter(np.where(valid, depth, np.inf), size=3, mode="nearest")
    per_px = np.tan(np.radians(edge_deg)) / float(K[0, 0])
    return valid & (hi - lo > 2.0 * per_px * depth)


def _smooth_uniform(rng: np.random.Generator, h: int, w: int, scale_px: float) -> np.ndarray:
    """float [H, W] in (0, 1), about uniform, spatially correlated over ~scale_px pixels."""
    gh, gw = max(2, int(np.ceil(h / scale_px)) + 1), max(2, int(np.ceil(w / scale_px)) + 1)
    g = cv2.resize(rng.standard_normal((gh, gw)).astype(np.float32), (w, h),
                   interpolation=cv2.INTER_CUBIC).astype(np.float64)
    return special.ndtr((g - g.mean()) / max(g.std(), 1e-9))


def luminance(rgb: np.ndarray) -> np.ndarray:
    """float [..., H, W] in [0, 1] (Rec. 601 weights) of uint8 rgb [..., H, W, 3]."""
    return np.asarray(rgb, np.float64) @ np.array([0.299, 0.587, 0.114]) / 255.0


def dropout_mask(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, cfg,
                 rng: np.random.Generator, *, dense: bool) -> np.ndarray:
    """bool [H, W]: measurements the sensor loses (grazing, edges where dense; dark blobs)."""
    h, w = depth.shape
    drop = np.zeros((h, w), bool)
    if dense:
        angle = np.degrees(np.arccos(np.clip(depth_normals_cos(depth, K), 0.0, 1.0)))
        p_grazing = special.expit((angle - float(cfg.grazing_deg)) / float(cfg.grazing_soft_deg))
        drop |= rng.random((h, w)) < p_grazing
        drop |= depth_edges(depth, K, float(cfg.edge_deg))
    dark = np.clip(1.0 - luminance(rgb) / float(cfg.dark_level), 0.0, 1.0)
    drop |= _smooth_uniform(rng, h, w, float(cfg.hole_scale_px)) < float(cfg.dark_drop) * dark
    return drop & (depth > 0)


def depth_camera_noise(depth: np.ndarray, cfg, rng: np.random.Generator) -> np.ndarray:
    """float [H, W] z-depth (m) with Kinect axial noise, quantised, limited to the range."""
    z = np.asarray(depth, np.float64)
    sigma = kinect_sigma(z, float(cfg.depth_sigma_a_m), float(cfg.depth_sigma_b_per_m2),
                         float(cfg.depth_sigma_z0_m))
    noisy = np.where(z > 0, z + sigma * rng.standard_normal(z.shape), 0.0)
    noisy = quantise_disparity(noisy, float(cfg.depth_disparity_step_px),
                               float(cfg.depth_focal_px), float(cfg.depth_baseline_m))
    in_range = (z >= float(cfg.depth_min_m)) & (z <= float(cfg.depth_max_m))
    return np.where(in_range & (noisy > 0), noisy, 0.0)


def lidar_range_noise(depth: np.ndarray, K: np.ndarray, sigma_m: float,
                      rng: np.random.Generator) -> np.ndarray:
    """float [H, W] z-depth (m) after Gaussian noise of sigma_m on the range along each ray."""
    z = np.asarray(depth, np.float64)
    h, w = z.shape
    ray_len = np.linalg.norm(camera.camera_dirs(K, camera.pixel_grid(h, w).astype(np.float64)),
                             axis=-1)  # range per metre of z-depth
    noisy = z + sigma_m / ray_len * rng.standard_normal(z.shape)
    return np.where((z > 0) & (noisy > 0), noisy, 0.0)


def noisy_depth(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, cfg, seed: int, *,
                lidar: bool, outdoor: bool) -> np.ndarray:
    """float32 [N, H, W]: the sensor's depth of exact depth [N, H, W] (m), rgb [N, H, W, 3]."""
    rng = np.random.default_rng([seed, _DEPTH_STREAM])
    out = np.empty(np.shape(depth), np.float32)
    for i in range(len(out)):
        z = np.asarray(depth[i], np.float64)
        drop = dropout_mask(z, rgb[i], K[i], cfg, rng, dense=not lidar)
        if outdoor:
            z = lidar_range_noise(z, K[i], float(cfg.lidar_sigma_m), rng)
        else:
            z = depth_camera_noise(z, cfg, rng)
        out[i] = np.where(drop, 0.0, z)
    return out


# ---- rgb --------------------------------------------------------------------------------
def image_motion_px(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, i: int) -> np.ndarray:
    """float [2]: mean (du, dv) of frame i's points seen from its next (else previous) frame."""
    n = len(c2w)
    j = i + 1 if i + 1 < n else i - 1
    if j < 0:
        return np.zeros(2)
    h, w = depth[i].shape
    v, u = (a.reshape(-1) for a in np.meshgrid(np.linspace(0, h - 1, 6).round().astype(int),
                                                np.linspace(0, w - 1, 6).round().astype(int),
                                                indexing="ij"))
    d = np.asarray(depth[i], np.float64)[v, u]
    ok = d > 0
    if not ok.any():
        return np.zeros(2)
    uv = np.stack([u, v], -1)[ok].astype(np.float64)
    pts = camera.camera_dirs(K[i], uv) * d[ok, None] @ c2w[i, :3, :3].T + c2w[i, :3, 3]
    uv_j, z_j = camera.project(pts, K[j], c2w[j])
    front = z_j > 1e-3
    if not front.any():
        return np.zeros(2)
    return (uv_j[front] - uv[front]).mean(axis=0) * (1.0 if j > i else -1.0)


def line_kernel(motion_px: np.ndarray) -> np.ndarray:
    """float32 [k, k] normalised box blur along the segment motion_px [2] (du, dv) centred."""
    length = float(np.hypot(*motion_px))
    half = int(np.ceil(length / 2))
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    for t in np.linspace(-0.5, 0.5, max(2, 4 * half + 1)):
        x, y = half + t * motion_px[0], half + t * motion_px[1]
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                            (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            if 0 <= x0 + dx < k.shape[1] and 0 <= y0 + dy < k.shape[0]:
                k[y0 + dy, x0 + dx] += wgt
    return k / k.sum()


def smooth_series(rng: np.random.Generator, n: int, dim: int, rho: float) -> np.ndarray:
    """float [n, dim] stationary AR(1) series with unit std and lag-1 correlation rho."""
    eps = rng.standard_normal((n, dim))
    out = np.empty((n, dim))
    out[0] = eps[0]
    for k in range(1, n):
        out[k] = rho * out[k - 1] + np.sqrt(1 - rho ** 2) * eps[k]
    return out


def exposure_gains(n: int, cfg, rng: np.random.Generator) -> np.ndarray:
    """float [N, 3] per-frame colour gains: exposure x white balance, log-gain clipped at 0.15."""
    exposure = float(cfg.exposure_sigma) * smooth_series(rng, n, 1, float(cfg.exposure_rho))
    balance = float(cfg.white_balance_sigma) * smooth_series(rng, n, 3, float(cfg.exposure_rho))
    return np.exp(np.clip(exposure + balance, -0.15, 0.15))


def noisy_rgb(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, cfg,
              seed: int) -> np.ndarray:
    """uint8 [N, H, W, 3] camera images of clean rgb, exact depth (m) and exact c2w."""
    rng = np.random.default_rng([seed, _RGB_STREAM])
    n = len(rgb)
    gains = exposure_gains(n, cfg, rng)
    full_well, read = float(cfg.rgb_full_well_e), float(cfg.rgb_read_noise_e)
    out = np.empty(np.shape(rgb), np.uint8)
    for i in range(n):
        img = np.asarray(rgb[i], np.float32) / 255.0
        motion = float(cfg.motion_blur) * image_motion_px(depth, K, c2w, i)
        length = float(np.hypot(*motion))
        if length > float(cfg.motion_blur_max_px):
            motion *= float(cfg.motion_blur_max_px) / length
        if length >= 0.5:
            img = cv2.filter2D(img, -1, line_kernel(motion), borderType=cv2.BORDER_REFLECT)
        electrons = np.clip(img * gains[i].astype(np.float32), 0.0, None) * full_well
        electrons += (np.sqrt(electrons + read ** 2)
                      * rng.standard_normal(electrons.shape).astype(np.float32))
        out[i] = np.clip(np.round(electrons / full_well * 255.0), 0, 255).astype(np.uint8)
    return out


# ---- poses ------------------------------------------------------------------------------
def random_walk(rng: np.random.Generator, n: int, rms_final: float, rho: float) -> np.ndarray:
    """float [n, 3] smooth walk from 0 at frame 0 whose final value has RMS norm rms_final."""
    if n < 2:
        return np.zeros((n, 3))
    eps = rng.standard_normal((n, 3))
    eps[0] = 0.0
    vel = np.empty_like(eps)
    vel[0] = 0.0
    for k in range(1, n):
        vel[k] = rho * vel[k - 1] + eps[k]
    walk = np.cumsum(vel, axis=0)
    # std of the last value per axis: eps_j (j >= 1) enters it with (1 - rho^(n-j)) / (1 - rho)
    j = np.arange(1, n)
    reach = (1 - rho ** (n - j)) / (1 - rho) if rho < 1 else (n - j).astype(np.float64)
    std_final = np.sqrt(np.sum(reach ** 2))
    return walk * (rms_final / np.sqrt(3) / std_final)


def drifted_poses(c2w: np.ndarray, cfg, seed: int) -> np.ndarray:
    """float64 [N, 4, 4]: exact c2w [N, 4, 4] with SLAM-like drift, frame 0 exact."""
    rng = np.random.default_rng([seed, _POSE_STREAM])
    n = len(c2w)
    rho = float(cfg.drift_smooth)
    t = random_walk(rng, n, float(cfg.drift_trans_m), rho)
    w = random_walk(rng, n, np.radians(float(cfg.drift_rot_deg)), rho)
    out = np.array(c2w, np.float64, copy=True)
    out[:, :3, :3] = Rotation.from_rotvec(w).as_matrix() @ out[:, :3, :3]
    out[:, :3, 3] += t
    out[0] = c2w[0]
    return out


# ---- the scene --------------------------------------------------------------------------
def sensor_mode(cfg) -> str:
    """config.data.synthetic.sensor, checked (an unknown mode is an error naming the key)."""
    mode = str(cfg.sensor)
    if mode not in SENSOR_MODES:
        raise ValueError(f"data.synthetic.sensor must be one of {SENSOR_MODES}, got {mode!r}")
    return mode


def apply_sensor(scene: Scene, cfg, *, seed: int, lidar: bool) -> Scene:
    """The Scene the method sees (see module docstring); cfg is config.data.synthetic."""
    if sensor_mode(cfg) == "clean":
        return scene
    rgb, depth = np.asarray(scene.rgb), np.asarray(scene.depth, np.float32)
    return dataclasses.replace(
        scene, validate=False,
        rgb=noisy_rgb(rgb, depth, scene.K, scene.c2w, cfg, seed),
        depth=noisy_depth(depth, rgb, scene.K, cfg, seed, lidar=lidar, outdoor=scene.outdoor),
        c2w=drifted_poses(scene.c2w, cfg, seed), gt_c2w=scene.c2w, gt_depth=depth,
        source=f"{scene.source}, sensor=realistic")
