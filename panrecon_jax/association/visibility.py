"""Which mesh vertices a frame sees, and which superface covers each pixel (a splat render).

A vertex is seen when it projects inside the image, lies in front of the camera and its camera
depth agrees with the frame's depth within `tol` m (observed depth, rendered depth where the
sensor has a hole): `panrecon_jax.data.camera.visible`. The coverage render gives each pixel
the label of the nearest seen vertex in the image (the nearest in depth where several
project to one pixel) when that vertex is close enough to cover it
(radius 0.75 x its projected edge spacing + 1 px: the largest gap between vertex projections
on a regular mesh) and the pixel's depth agrees with the vertex depth within `tol`: a cheap,
vectorised stand-in for a z-buffer raster of the faces (seen vertices already passed the
depth test, so no second z-test is needed). Pixels without depth stay uncovered (-1).

Images here may be subsampled by `stride`: pixel [i, j] of the coarse image is pixel
[i * stride, j * stride] of the full one, and `scaled_intrinsics` gives the matching K.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def scaled_intrinsics(K: np.ndarray, stride: int) -> np.ndarray:
    """K float64 [3, 3] of the image subsampled as image[::stride, ::stride]."""
    K = np.array(K, np.float64)
    K[:2] /= float(stride)
    return K


def vertex_spacing(vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean length float64 [V] (m) of the mesh edges int [E, 2] at each vertex (0 if none)."""
    n = vertices.shape[0]
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    total = np.bincount(edges[:, 0], length, n) + np.bincount(edges[:, 1], length, n)
    count = np.bincount(edges[:, 0], minlength=n) + np.bincount(edges[:, 1], minlength=n)
    return total / np.maximum(count, 1)


def merged_depth(depth: np.ndarray, rendered_depth: np.ndarray | None) -> np.ndarray:
    """float32 [H, W] observed depth (m) with the rendered depth filling its holes (0 = none)."""
    depth = np.asarray(depth, np.float32)
    depth = np.where(np.isfinite(depth), depth, 0.0)
    if rendered_depth is None:
        return depth
    rendered_depth = np.asarray(rendered_depth, np.float32)
    if rendered_depth.shape != depth.shape:
        raise ValueError(f"rendered depth {rendered_depth.shape} must match depth {depth.shape}")
    fill = np.isfinite(rendered_depth) & (rendered_depth > 0)
    return np.where(depth > 0, depth, np.where(fill, rendered_depth, 0.0)).astype(np.float32)


def seen_vertices(vertices: np.ndarray, K: np.ndarray, c2w: np.ndarray, depth: np.ndarray, *,
                  tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seen vertex ids int64 [n], their flat pixel int64 [n] and camera depth float64 [n] (m).

    The test of `panrecon_jax.data.camera.visible`, written per coordinate because NumPy's
    matmul with an inner size of 3 is ~5x slower than three multiply-adds on 300k points.
    vertices: float64 [V, 3] world m (or a `columns` tuple); depth: float32 [H, W] m
    (0 = none, holes pre-filled).
    """
    h, w = depth.shape
    idx, u, v, z = _project(vertices, K, c2w)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx, z, pix = idx[inside], z[inside], v[inside] * w + u[inside]
    d = np.asarray(depth, np.float64).reshape(-1)[pix]
    seen = (d > 0) & (np.abs(z - d) <= tol)
    return idx[seen], pix[seen], z[seen]


def _project(vertices, K: np.ndarray, c2w: np.ndarray):
    """(ids int64 [n], u int64 [n], v int64 [n] nearest pixel, z float64 [n] m) of the
    vertices in front of the camera (`seen_vertices`' arguments)."""
    x, y, zw = vertices if isinstance(vertices, tuple) else columns(vertices)
    c2w = np.asarray(c2w, np.float64)
    K = np.asarray(K, np.float64)
    R, t = c2w[:3, :3], c2w[:3, 3]
    z = x * R[0, 2] + y * R[1, 2] + zw * R[2, 2] - float(t @ R[:, 2])
    idx = np.flatnonzero(z > 1e-6)
    xs, ys, zs = x[idx], y[idx], zw[idx]
    z = z[idx]
    xc = xs * R[0, 0] + ys * R[1, 0] + zs * R[2, 0] - float(t @ R[:, 0])
    yc = xs * R[0, 1] + ys * R[1, 1] + zs * R[2, 1] - float(t @ R[:, 1])
    u = np.floor((K[0, 0] * xc + K[0, 1] * yc) / z + K[0, 2] + 0.5).astype(np.int64)
    v = np.floor((K[1, 0] * xc + K[1, 1] * yc) / z + K[1, 2] + 0.5).astype(np.int64)
    return idx, u, v, z


def splat_radius_px(spacing: np.ndarray, z: np.ndarray, focal: float) -> np.ndarray:
    """float [n] px a vertex covers: 0.75 x its projected edge spacing + 1 px (module doc).

    spacing: float [n] m; z: float [n] camera depth m; focal: pixels.
    """
    return 0.75 * focal * spacing / np.maximum(z, 1e-6) + 1.0


def mesh_depth(vertices, spacing: np.ndarray, K: np.ndarray, c2w: np.ndarray,
               shape: tuple[int, int], *, splat: bool = True,
               max_radius_px: int = 4) -> np.ndarray:
    """float32 [H, W] z-depth m of the mesh's own vertices (0 = no vertex: sky), no tracing.

    A z-buffer: each pixel keeps the nearest camera z of the vertices projecting to it. With
    `splat`, pixels no vertex lands on take the nearest z of the vertices whose splat disk
    (`splat_radius_px`, at most `max_radius_px`) covers them, so the gaps between the
    projections of a near surface get its depth; at a vertex's pixel a splat wins only where
    it is more than its vertex's edge spacing nearer (a sparse occluder in front, not a
    neighbour on the same slanted surface). Vertices projecting just outside the image do
    not splat into it. vertices: float64 [V, 3] world m (or a `columns` tuple); spacing:
    float [V] m (`vertex_spacing`); K [3, 3]; c2w [4, 4] camera-to-world; shape (H, W).
    """
    h, w = shape
    idx, u, v, z = _project(vertices, K, c2w)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    at_vertex = np.full(h * w, np.inf)
    np.minimum.at(at_vertex, v[inside] * w + u[inside], z[inside])
    if not splat or idx.size == 0:
        return np.where(np.isfinite(at_vertex), at_vertex, 0.0).astype(np.float32).reshape(h, w)
    s = np.asarray(spacing, np.float64)[idx]
    r = np.minimum(splat_radius_px(s, z, float(np.asarray(K)[0, 0])), float(max_radius_px))
    disk = np.full(h * w, np.inf)  # nearest splat z, for pixels no vertex lands on
    front = np.full(h * w, np.inf)  # nearest splat z + its edge spacing, the occlusion test
    reach = int(np.floor(r.max()))
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            if dx == 0 and dy == 0:
                continue
            uu, vv = u + dx, v + dy
            sel = (r * r >= dx * dx + dy * dy) & (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            pix = vv[sel] * w + uu[sel]
            np.minimum.at(disk, pix, z[sel])
            np.minimum.at(front, pix, z[sel] + s[sel])
    out = np.where(np.isfinite(at_vertex) & (at_vertex <= front), at_vertex, disk)
    return np.where(np.isfinite(out), out, 0.0).astype(np.float32).reshape(h, w)


def columns(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contiguous float64 x, y, z [V] of vertices [V, 3], reused by `seen_vertices`."""
    v = np.asarray(vertices, np.float64)
    return tuple(np.ascontiguousarray(v[:, i]) for i in range(3))


def coverage_render(labels: np.ndarray, pix: np.ndarray, z: np.ndarray, radius_m: np.ndarray,
                    focal: float, depth: np.ndarray, *, tol: float) -> np.ndarray:
    """int64 [H, W] label of the seen vertex covering each pixel, -1 where none does.

    labels: int [n] label of each seen vertex (e.g. its superface); pix: int [n] flat pixel;
    z: float [n] camera depth m; radius_m: float [n] vertex spacing m; focal: pixels;
    depth: float [H, W] m used for the agreement test.
    """
    h, w = depth.shape
    out = np.full(h * w, -1, np.int64)
    if pix.size == 0:
        return out.reshape(h, w)
    # One vertex per pixel: the nearest (a z-buffer over the seen vertices).
    order = np.lexsort((z, pix))
    ps = pix[order]
    head = np.r_[True, ps[1:] != ps[:-1]]
    upix, first = ps[head], order[head]
    out[upix] = labels[first]
    zimg = np.zeros(h * w)
    zimg[upix] = z[first]
    rimg = np.zeros(h * w)
    rimg[upix] = splat_radius_px(radius_m[first], z[first], focal)
    empty = (out < 0).reshape(h, w)
    if not empty.any():
        return out.reshape(h, w)
    dist, (iy, ix) = ndimage.distance_transform_edt(empty, return_indices=True)
    near = (iy * w + ix).reshape(-1)
    d = np.asarray(depth, np.float64).reshape(-1)
    ok = (empty.reshape(-1) & (dist.reshape(-1) <= rimg[near]) & (d > 0)
          & (np.abs(d - zimg[near]) <= tol))
    out[ok] = out[near[ok]]
    return out.reshape(h, w)
