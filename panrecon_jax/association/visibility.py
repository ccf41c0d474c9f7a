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
`mesh_depth` is a z-buffer raster of the mesh's faces: the hole depth of
config.association.hole_depth='mesh' (no sphere tracing; pixels no face covers stay 0).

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


def _faces_in_view(faces: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray,
                   shape: tuple[int, int], near_m: float) -> np.ndarray:
    """int64 [F', 3]: the faces whose image bounding box holds a pixel centre of the (H, W)
    image, every vertex beyond near_m. Decided from small integers per vertex (the clipped
    ceil and floor of u and v), so the per-face work is gathers of int16 (int32 past 32k
    pixels): most of a street's 1.5M faces lie behind or beside each camera or are far and
    smaller than a pixel.
    u, v float [V] image coordinates; z float [V] m; faces int [F, 3]."""
    h, w = shape
    near = ~(z > near_m)  # as the raster's test, NaN included
    small = np.int16 if max(h, w) < 2 ** 15 - 1 else np.int32
    lo_u = np.clip(np.ceil(u), 0, w).astype(small)
    hi_u = np.clip(np.floor(u), -1, w - 1).astype(small)
    lo_v = np.clip(np.ceil(v), 0, h).astype(small)
    hi_v = np.clip(np.floor(v), -1, h - 1).astype(small)
    corners = [np.ascontiguousarray(faces[:, k]) for k in range(3)]
    too_near = near[corners[0]] | near[corners[1]] | near[corners[2]]

    def spans(lo, hi):
        first = np.minimum(np.minimum(lo[corners[0]], lo[corners[1]]), lo[corners[2]])
        last = np.maximum(np.maximum(hi[corners[0]], hi[corners[1]]), hi[corners[2]])
        return last >= first

    return faces[spans(lo_u, hi_u) & spans(lo_v, hi_v) & ~too_near].astype(np.int64)


def mesh_depth_frames(mesh, K: np.ndarray, c2w: np.ndarray, shape: tuple[int, int]):
    """frame index i -> `mesh_depth` of `mesh` in frame i (K [N, 3, 3], c2w [N, 4, 4]): the
    hole depth of config.association.hole_depth='mesh', one frame at a time."""
    cols, faces = columns(mesh.vertices), np.asarray(mesh.faces)
    return lambda i: mesh_depth(cols, faces, K[i], c2w[i], shape)


def mesh_depth(vertices, faces: np.ndarray, K: np.ndarray, c2w: np.ndarray,
               shape: tuple[int, int], *, near_m: float = 0.05,
               chunk: int = 1 << 21) -> np.ndarray:
    """float32 [H, W] z-depth m of the nearest mesh face at each pixel centre (0 = none: sky).

    A z-buffer raster of the faces, vectorised over (face, pixel of its bounding box) pairs,
    `chunk` pairs at a time: each pixel centre inside a projected triangle takes its
    perspective-correct z (1/z interpolated in the image), the least over the faces. Faces
    with a vertex nearer than `near_m` (the hole tracer's near plane) are left out, not
    clipped. vertices: float64 [V, 3] world m (or a `columns` tuple); faces: int [F, 3];
    K [3, 3]; c2w [4, 4] camera-to-world; shape (H, W). Pixel centres at integer (u, v), as
    `seen_vertices` rounds (docs/conventions.md).
    """
    h, w = shape
    x, y, zw = vertices if isinstance(vertices, tuple) else columns(vertices)
    c2w = np.asarray(c2w, np.float64)
    K = np.asarray(K, np.float64)
    R, t = c2w[:3, :3], c2w[:3, 3]
    xc = x * R[0, 0] + y * R[1, 0] + zw * R[2, 0] - float(t @ R[:, 0])
    yc = x * R[0, 1] + y * R[1, 1] + zw * R[2, 1] - float(t @ R[:, 1])
    z = x * R[0, 2] + y * R[1, 2] + zw * R[2, 2] - float(t @ R[:, 2])
    zs = np.maximum(z, 1e-9)
    u = (K[0, 0] * xc + K[0, 1] * yc) / zs + K[0, 2]
    v = (K[1, 0] * xc + K[1, 1] * yc) / zs + K[1, 2]
    f = _faces_in_view(np.asarray(faces).reshape(-1, 3), u, v, z, shape, near_m)
    fu, fv, fz = u[f], v[f], z[f]  # [F, 3] each
    area = ((fu[:, 1] - fu[:, 0]) * (fv[:, 2] - fv[:, 0])
            - (fu[:, 2] - fu[:, 0]) * (fv[:, 1] - fv[:, 0]))
    u0 = np.clip(np.ceil(fu.min(1)), 0, w).astype(np.int64)
    u1 = np.clip(np.floor(fu.max(1)), -1, w - 1).astype(np.int64)
    v0 = np.clip(np.ceil(fv.min(1)), 0, h).astype(np.int64)
    v1 = np.clip(np.floor(fv.max(1)), -1, h - 1).astype(np.int64)
    keep = (u1 >= u0) & (v1 >= v0) & (np.abs(area) > 1e-12)
    f_ids = np.flatnonzero(keep)
    bw = (u1 - u0 + 1)[f_ids]
    count = bw * (v1 - v0 + 1)[f_ids]
    buf = np.full(h * w, np.inf)
    ends = np.cumsum(count)
    start = 0
    while start < f_ids.size:
        base = int(ends[start - 1]) if start else 0
        stop = max(int(np.searchsorted(ends, base + chunk, side="right")), start + 1)
        n = count[start:stop]
        sel = np.repeat(np.arange(start, stop), n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        fi = f_ids[sel]
        px = u0[fi] + k % bw[sel]
        py = v0[fi] + k // bw[sel]
        a, b, c = fu[fi].T, fv[fi].T, fz[fi].T
        # barycentric weights of the pixel centre (edge functions over the signed area)
        w0 = ((a[1] - px) * (b[2] - py) - (a[2] - px) * (b[1] - py)) / area[fi]
        w1 = ((a[2] - px) * (b[0] - py) - (a[0] - px) * (b[2] - py)) / area[fi]
        w2 = 1.0 - w0 - w1
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        depth = 1.0 / (w0 / c[0] + w1 / c[1] + w2 / c[2])[inside]
        np.minimum.at(buf, (py * w + px)[inside], depth)
        start = stop
    return np.where(np.isfinite(buf), buf, 0.0).astype(np.float32).reshape(h, w)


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
    rimg[upix] = 0.75 * focal * radius_m[first] / np.maximum(z[first], 1e-6) + 1.0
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


def grow_masks(mask_id: np.ndarray, depth: np.ndarray, radius_m: float, focal: float, *,
               thin_ratio: float | None = None) -> np.ndarray:
    """int64 [H, W] mask ids grown over unmasked pixels by `radius_m` projected at each pixel.

    mask_id: int [H, W], 0 = in no mask; depth: float [H, W] m (0 = none: never grown);
    radius_m: world radius m (e.g. a mesh cell: how far a reconstruction's surface may lie
    outside the object the mask outlines); focal: pixels. A pixel takes the id of the
    nearest masked pixel within focal * radius_m / depth pixels. thin_ratio: grow only the
    masks whose inscribed half-width is under thin_ratio times that reach at their median
    depth (a wide mask's overlaps barely change; growing it would only reach its neighbours).
    """
    mask_id = np.asarray(mask_id, np.int64)
    empty = mask_id == 0
    if radius_m <= 0 or empty.all() or not empty.any():
        return mask_id
    d = np.asarray(depth, np.float64)
    source = mask_id
    if thin_ratio is not None:
        source = mask_id.copy()
        for k, box in enumerate(ndimage.find_objects(np.maximum(mask_id, 0)), start=1):
            if box is None:
                continue
            inside = mask_id[box] == k
            z = d[box][inside & (d[box] > 0)]
            if z.size == 0:
                continue
            # zeros around the box where the image goes on (the image's edge is no boundary)
            pad = [(int(b.start > 0), int(b.stop < n)) for b, n in zip(box, mask_id.shape)]
            half_width = ndimage.distance_transform_edt(np.pad(inside, pad)).max()
            if half_width >= thin_ratio * focal * radius_m / float(np.median(z)):
                source[box][inside] = -1  # kept, but grows nowhere
    dist, (iy, ix) = ndimage.distance_transform_edt(empty, return_indices=True)
    reach = focal * radius_m / np.maximum(d, 1e-6)
    grow = empty & (d > 0) & (dist <= reach)
    grow &= source[iy, ix] > 0
    out = mask_id.copy()
    out[grow] = mask_id[iy[grow], ix[grow]]
    return out
