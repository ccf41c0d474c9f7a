"""Figures for the report: GT | prediction grids of test views and a top view of the mesh.

Images are uint8 RGB [H, W, 3]. The top view is an orthographic raster of the mesh looking
down the world up axis, with a NumPy z-buffer (no OpenGL: these machines are headless).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import cv2
import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import palettes

GAP = 4  # pixels between panels
HEADER = 18  # pixels of the caption strip above a column
BACKGROUND = 255


def as_uint8_rgb(image: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] from uint8 or float-in-[0, 1] RGB [H, W, 3]."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an RGB image [H, W, 3], got shape {image.shape}")
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(np.nan_to_num(image.astype(np.float64)), 0, 1) * 255).astype(np.uint8)


def _caption(text: str, width: int) -> np.ndarray:
    strip = np.full((HEADER, width, 3), BACKGROUND, np.uint8)
    cv2.putText(strip, text, (3, HEADER - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    return strip


def image_grid(rows: Sequence[Sequence[np.ndarray]], *,
               column_titles: Sequence[str] | None = None) -> np.ndarray:
    """uint8 [H', W', 3]: panels (uint8 RGB, one size per column) laid out with white gaps."""
    if not rows or not rows[0]:
        raise ValueError("image_grid needs at least one row with one panel")
    ncol = len(rows[0])
    if any(len(r) != ncol for r in rows):
        raise ValueError(f"image_grid: every row needs {ncol} panels")
    rows = [[as_uint8_rgb(p) for p in r] for r in rows]
    heights = [max(p.shape[0] for p in r) for r in rows]
    widths = [max(r[c].shape[1] for r in rows) for c in range(ncol)]
    top = HEADER if column_titles else 0
    canvas = np.full((top + sum(heights) + GAP * (len(rows) - 1),
                      sum(widths) + GAP * (ncol - 1), 3), BACKGROUND, np.uint8)
    x0s = np.concatenate([[0], np.cumsum(np.add(widths, GAP))[:-1]]).astype(int)
    y0s = top + np.concatenate([[0], np.cumsum(np.add(heights, GAP))[:-1]]).astype(int)
    if column_titles:
        if len(column_titles) != ncol:
            raise ValueError(f"image_grid: {len(column_titles)} titles for {ncol} columns")
        for x0, w, title in zip(x0s, widths, column_titles):
            canvas[:HEADER, x0:x0 + w] = _caption(title, w)
    for y0, r in zip(y0s, rows):
        for x0, p in zip(x0s, r):
            canvas[y0:y0 + p.shape[0], x0:x0 + p.shape[1]] = p
    return canvas


def comparison_figure(gt: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray],
                      classes: ClassRegistry) -> np.ndarray:
    """uint8 grid for one view: columns GT | prediction; rows rgb, semantic, instance.

    gt, pred: 'rgb' [H, W, 3] (uint8 or float in [0, 1]), 'semantic' and 'instance' int [H, W].
    """
    rows = []
    for key in ("rgb", "semantic", "instance"):
        pair = []
        for side, images in (("GT", gt), ("prediction", pred)):
            if key not in images:
                raise ValueError(f"comparison_figure: {side} view lacks {key!r}")
            image = np.asarray(images[key])
            if key == "semantic":
                image = palettes.semantic_colors(image, classes)
            elif key == "instance":
                image = palettes.instance_colors(image)
            pair.append(image)
        rows.append(pair)
    return image_grid(rows, column_titles=("GT", "prediction"))


def _basis(up: np.ndarray) -> np.ndarray:
    """float [3, 3] rows (right, forward, up), right-handed, for a top-down view along -up."""
    up = np.asarray(up, np.float64)
    if up.shape != (3,) or not np.linalg.norm(up) > 0:
        raise ValueError(f"up must be a non-zero 3-vector, got {up}")
    up = up / np.linalg.norm(up)
    seed = np.eye(3)[np.argmin(np.abs(up))]
    right = np.cross(seed, up)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(up, right), up])


def top_view(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, *,
             up: np.ndarray = (0.0, 0.0, 1.0), size: int = 512,
             face_mask: np.ndarray | None = None,
             max_candidates: int = 4_000_000) -> np.ndarray:
    """uint8 [H, W, 3] orthographic top-down raster of a vertex-coloured mesh, shaded by slope.

    vertices: float [V, 3] metres; faces: int [F, 3]; colors: uint8 [V, 3]; up: world up [3];
    size: pixels along the longer side; face_mask: bool [F], faces to draw (default all).
    Each pixel shows the highest face over it, coloured by the face's nearest vertex (labels
    do not blend) and darkened where the surface is steep. Background is white.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    colors = np.asarray(colors)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"top_view: need vertices [V, 3] and faces [F, 3], got "
                         f"{vertices.shape} and {faces.shape}")
    if colors.shape != vertices.shape or colors.dtype != np.uint8:
        raise ValueError(f"top_view: colors must be uint8 {vertices.shape}, got "
                         f"{colors.dtype} {colors.shape}")
    if face_mask is not None:
        faces = faces[np.asarray(face_mask, bool)]
    basis = _basis(up)
    local = vertices @ basis.T  # [V, 3] (right, forward, height)
    used = np.unique(faces) if len(faces) else np.arange(len(vertices))
    if len(used) == 0:
        return np.full((size, size, 3), BACKGROUND, np.uint8)
    lo, hi = local[used, :2].min(0), local[used, :2].max(0)
    extent = max(float((hi - lo).max()), 1e-9)
    px_per_m = (size - 1) / extent
    width, height = (np.ceil((hi - lo) * px_per_m).astype(int) + 1).tolist()
    # Pixel coords: column along right, row along -forward (north at the top).
    xy = np.stack([(local[:, 0] - lo[0]) * px_per_m, (hi[1] - local[:, 1]) * px_per_m], -1)
    zbuf = np.full(height * width, -np.inf)
    cbuf = np.full((height * width, 3), BACKGROUND, np.float64)

    normals = np.cross(local[faces[:, 1]] - local[faces[:, 0]],
                       local[faces[:, 2]] - local[faces[:, 0]])
    norm = np.linalg.norm(normals, axis=1)
    shade = 0.45 + 0.55 * np.abs(normals[:, 2]) / np.maximum(norm, 1e-20)
    tri = xy[faces]  # [F, 3, 2]
    bb_lo = np.clip(np.floor(tri.min(1)), 0, [width - 1, height - 1]).astype(np.int64)
    bb_hi = np.clip(np.ceil(tri.max(1)), 0, [width - 1, height - 1]).astype(np.int64)
    counts = np.prod(bb_hi - bb_lo + 1, axis=1)
    # Chunks of faces whose bounding boxes hold at most max_candidates pixels together.
    chunk_id = np.cumsum(counts) // max(max_candidates, 1)
    face_z = local[:, 2][faces]  # [F, 3]
    face_rgb = colors[faces].astype(np.float64) * shade[:, None, None]  # [F, 3, 3]
    for c in np.unique(chunk_id):
        sel = np.flatnonzero(chunk_id == c)
        _raster_chunk(sel, tri, bb_lo, bb_hi, counts, face_z, face_rgb, width, zbuf, cbuf)
    return np.round(cbuf).astype(np.uint8).reshape(height, width, 3)


def _raster_chunk(sel, tri, bb_lo, bb_hi, counts, face_z, face_rgb, width, zbuf, cbuf):
    """Rasterise faces `sel` into the flat z-buffer zbuf [P] and colour buffer cbuf [P, 3]."""
    n = counts[sel]
    face = np.repeat(sel, n)
    start = np.cumsum(n) - n
    offset = np.arange(n.sum()) - np.repeat(start, n)
    bw = (bb_hi[sel, 0] - bb_lo[sel, 0] + 1)[np.repeat(np.arange(len(sel)), n)]
    px = bb_lo[face, 0] + offset % bw
    py = bb_lo[face, 1] + offset // bw
    p = np.stack([px, py], -1).astype(np.float64)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    w0 = (b[:, 0] - p[:, 0]) * (c[:, 1] - p[:, 1]) - (b[:, 1] - p[:, 1]) * (c[:, 0] - p[:, 0])
    w1 = (c[:, 0] - p[:, 0]) * (a[:, 1] - p[:, 1]) - (c[:, 1] - p[:, 1]) * (a[:, 0] - p[:, 0])
    degenerate = np.abs(area) < 1e-12
    safe = np.where(degenerate, 1.0, area)
    bary = np.stack([w0 / safe, w1 / safe, 1.0 - (w0 + w1) / safe], -1)
    # Faces thinner than a pixel still cover the pixel nearest to their first corner.
    inside = (bary >= -1e-9).all(1) & ~degenerate
    near_corner = (np.abs(p - a) <= 0.5).all(1) & ~inside
    keep = inside | near_corner
    bary = np.where(inside[:, None], bary, np.eye(3)[0])
    face, bary, pix = face[keep], bary[keep], (py * width + px)[keep]
    z = (bary * face_z[face]).sum(1)
    rgb = face_rgb[face, np.argmax(bary, 1)]
    # Highest candidate per pixel, then against what the buffer already holds.
    order = np.lexsort((z, pix))
    pix, z, rgb = pix[order], z[order], rgb[order]
    last = np.r_[pix[1:] != pix[:-1], True] if len(pix) else np.zeros(0, bool)
    pix, z, rgb = pix[last], z[last], rgb[last]
    win = z > zbuf[pix]
    zbuf[pix[win]] = z[win]
    cbuf[pix[win]] = rgb[win]


def panoptic_top_view(vertices: np.ndarray, faces: np.ndarray, semantic: np.ndarray,
                      instance: np.ndarray, classes: ClassRegistry, *,
                      up: np.ndarray = (0.0, 0.0, 1.0), size: int = 512,
                      hide: Sequence[str] = ("ceiling",)) -> np.ndarray:
    """Top view of the labelled mesh in panoptic colours, without the classes named in `hide`
    (a ceiling would cover an indoor scene). Shapes as top_view; semantic, instance int [V]."""
    colors = palettes.panoptic_colors(semantic, instance, classes)
    hidden = np.isin(np.asarray(semantic),
                     [classes.id_of(n) for n in hide if classes.id_of(n) > 0])
    face_mask = ~hidden[np.asarray(faces)].all(1)
    return top_view(vertices, faces, colors, up=up, size=size, face_mask=face_mask)
