"""Dense image features: the pixel <-> feature-cell mapping, area pooling, PCA to 64-d.

Axis convention: a feature map is float [h, w, c] at low resolution (DINOv2: one cell per
14 x 14 patch). Every backend's map covers the whole frame evenly, so for a frame of H x W
pixels, feature cell (i, j) is centred at pixel

    u = (j + 0.5) * W / w - 0.5,    v = (i + 0.5) * H / h - 0.5

(integer pixel coordinates are pixel centres, OpenCV; u = column, v = row). Conversely pixel
(u, v) sits at the continuous cell coordinate x = (u + 0.5) * w / W - 0.5,
y = (v + 0.5) * h / H - 0.5; `sample_features` interpolates bilinearly there, clamping at
the border (the stage-2 ray batcher uses the same mapping).

The paper compresses DINOv2 features by PCA to 64 dimensions; we fit ONE PCA on a seeded
sample of feature vectors drawn uniformly from all frames' cells.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def feature_grid(hw: tuple[int, int], patch: int = 14) -> tuple[int, int]:
    """(h, w) = (ceil(H / patch), ceil(W / patch)): the ViT patch grid of an H x W frame."""
    return -(-int(hw[0]) // patch), -(-int(hw[1]) // patch)


def area_weights(n_in: int, n_out: int) -> np.ndarray:
    """float64 [n_out, n_in]: share of input pixel p in output cell o (rows sum to 1).

    Output cell o spans [o * n_in / n_out, (o + 1) * n_in / n_out) in pixel units, the
    same box as OpenCV's INTER_AREA resize.
    """
    edges = np.arange(n_out + 1) * (n_in / n_out)
    lo = np.maximum(edges[:-1, None], np.arange(n_in)[None, :])
    hi = np.minimum(edges[1:, None], np.arange(n_in)[None, :] + 1.0)
    w = np.clip(hi - lo, 0.0, None)
    return w / w.sum(1, keepdims=True)


def area_pool(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """float [h, w, c]: x float [H, W, c] averaged over each cell's pixel box."""
    wy = area_weights(x.shape[0], int(hw[0]))
    wx = area_weights(x.shape[1], int(hw[1]))
    return np.einsum("ih,hwc,jw->ijc", wy, x, wx, optimize=True)


def sample_features(features: np.ndarray, uv: np.ndarray, frame_hw: tuple[int, int]) -> np.ndarray:
    """float32 [M, D]: bilinear samples of features [h, w, D] at pixels uv float [M, 2] (u, v)."""
    features = np.asarray(features)
    uv = np.asarray(uv, np.float64)
    if features.ndim != 3:
        raise ValueError(f"features must be [h, w, D], got {features.shape}")
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be [M, 2] pixel coordinates (u, v), got {uv.shape}")
    h, w = features.shape[:2]
    height, width = int(frame_hw[0]), int(frame_hw[1])
    x = np.clip((uv[:, 0] + 0.5) * w / width - 0.5, 0.0, w - 1.0)
    y = np.clip((uv[:, 1] + 0.5) * h / height - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2) if w > 1 else np.zeros(len(x), np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros(len(y), np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    f = features.astype(np.float32)
    top = f[y0, x0] * (1 - fx) + f[y0, x1] * fx
    bottom = f[y1, x0] * (1 - fx) + f[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class PCA:
    """x_reduced = (x - mean) @ components.T; components are orthonormal rows."""

    mean: np.ndarray  # float32 [c]
    components: np.ndarray  # float32 [D, c]
    explained_variance: np.ndarray  # float32 [D], variance along each component
    explained_ratio: np.ndarray  # float32 [D], share of the total variance

    @property
    def dim(self) -> int:
        return int(self.components.shape[0])

    def transform(self, x: np.ndarray) -> np.ndarray:
        """float32 [..., D] from features x float [..., c]."""
        x = np.asarray(x, np.float32)
        if x.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"features have {x.shape[-1]} channels, the PCA basis "
                             f"{self.mean.shape[0]}")
        return (x - self.mean) @ self.components.T

    def to_arrays(self) -> dict[str, np.ndarray]:
        return dict(mean=self.mean, components=self.components,
                    explained_variance=self.explained_variance,
                    explained_ratio=self.explained_ratio)

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "PCA":
        return cls(*(np.asarray(d[k], np.float32) for k in
                     ("mean", "components", "explained_variance", "explained_ratio")))


def fit_pca(samples: np.ndarray, dim: int) -> PCA:
    """PCA of samples float [n, c] to `dim` components (eigh of the covariance, float64).

    Signs are fixed (largest-magnitude entry of each component positive) so the basis is
    reproducible.
    """
    x = np.asarray(samples, np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"PCA needs samples [n >= 2, c], got {x.shape}")
    n, c = x.shape
    if not 1 <= dim <= c:
        raise ValueError(f"PCA dimension {dim} must be in 1..{c} (the feature channels); "
                         "lower perception.features.pca_dim")
    if not np.isfinite(x).all():
        raise ValueError("PCA samples contain NaN or inf feature values")
    mean = x.mean(0)
    xc = x - mean
    cov = xc.T @ xc / (n - 1)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1][:dim]
    evals = np.clip(evals[order], 0.0, None)
    comps = evecs[:, order].T
    sign = np.sign(comps[np.arange(dim), np.abs(comps).argmax(1)])
    comps = comps * np.where(sign == 0, 1.0, sign)[:, None]
    total = max(float(np.trace(cov)), 1e-30)
    return PCA(mean.astype(np.float32), comps.astype(np.float32), evals.astype(np.float32),
               (evals / total).astype(np.float32))


def sample_cells(cells_per_frame: np.ndarray, num: int,
                 rng: np.random.Generator) -> list[np.ndarray]:
    """Per frame, sorted int64 cell indices: `num` cells drawn without replacement overall.

    cells_per_frame: int [N], h * w of each frame. Uniform over all cells of all frames.
    """
    counts = np.asarray(cells_per_frame, np.int64)
    total = int(counts.sum())
    pick = np.sort(rng.choice(total, size=min(int(num), total), replace=False))
    starts = np.concatenate([[0], np.cumsum(counts)])
    frame = np.searchsorted(starts, pick, side="right") - 1
    return [pick[frame == i] - starts[i] for i in range(len(counts))]
