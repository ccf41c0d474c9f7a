"""The `simulated` DINOv2: a stand-in computed from the RGB image alone (no labels, no depth).

We cannot ship DINOv2 weights, so this backend plays its part with a fixed, hand-made
feature: it looks at the pixels of one frame only and reads no label, instance id, depth or
mesh, so it runs on any scan (e.g. the unlabelled 7-Scenes frames). Per frame:

1. per pixel, a filter bank (OpenCV): CIE Lab colour (L, a, b) and its square (for the
   within-cell colour spread), and texture: steerable derivative-of-Gaussian energies
   sqrt(d1^2 + d2^2) (first and second directional derivative, a quadrature-like pair) at 4
   orientations and 3 scales (sigma = 1, 2, 4 px, scale-normalised), and the magnitude of
   the Laplacian of Gaussian (blobs) at the same scales;
2. area-pooled to the ViT patch grid ceil(H/14) x ceil(W/14) (`features.area_pool`, the cell
   mapping of the `features` module); per cell: mean Lab, Lab std, mean energies;
3. context: the same descriptor averaged over the 3 x 3 neighbouring cells is appended (ViT
   tokens see beyond their patch), each channel scaled by a fixed constant to ~unit range;
4. a fixed random one-layer network, seeded from config.seed: f = relu(W z + b) / sqrt(384),
   W [384, 42] Gaussian, giving a dense, non-negative, full-rank 384-d token per cell.

It behaves like a generic self-supervised feature in the ways that matter here: surfaces
that look alike (colour and texture) get close tokens whatever their class, so the
distilled feature field and label propagation work exactly as far as appearance goes. And
it fails like one, only more so: classes that look alike are confused (a wooden chair and a
wooden table, a white cabinet and a white wall); one surface changes its token with
shading, with distance (the texture frequency moves between scales) and with the viewing
angle; a cell on a boundary mixes both sides; untextured regions of similar colour are
indistinguishable. Unlike DINOv2 it has no notion of object parts or semantics beyond
appearance, so it is a pessimistic stand-in. The oracle that reads ground truth instead is
`features.backend=oracle` (`simulated_features`).
"""

from __future__ import annotations

import cv2
import ml_collections
import numpy as np

from panrecon_jax.perception.features import area_pool, feature_grid
from panrecon_jax.perception.simulated_features import DINO_DIM, DINO_PATCH

SCALES_PX = (1.0, 2.0, 4.0)  # derivative-of-Gaussian sigmas, pixels
ORIENTATIONS = np.deg2rad([0.0, 45.0, 90.0, 135.0])
# Fixed per-channel divisors (typical magnitudes on indoor images) so every channel of the
# cell descriptor is ~unit: mean L a b, std L a b, energies, |LoG|.
LAB_SCALE = np.array([20.0, 15.0, 15.0], np.float32)
LAB_STD_SCALE = np.array([10.0, 6.0, 6.0], np.float32)
ENERGY_SCALE = 0.05
LOG_SCALE = 0.05


def pixel_filter_bank(rgb: np.ndarray) -> np.ndarray:
    """float32 [H, W, 6 + 5 * len(SCALES_PX)]: Lab, Lab^2, oriented energies, |LoG| per pixel.

    rgb: uint8 [H, W, 3]. Lab centred (L - 50), so squares measure spread around mid-grey.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    lab[..., 0] -= 50.0
    gray = np.ascontiguousarray(lab[..., 0] + 50.0) / 100.0
    channels = [lab, lab * lab]
    cos, sin = np.cos(ORIENTATIONS), np.sin(ORIENTATIONS)
    for sigma in SCALES_PX:
        g = cv2.GaussianBlur(gray, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        d = {k: cv2.Sobel(g, cv2.CV_32F, dx, dy, ksize=3, borderType=cv2.BORDER_REFLECT)
             for k, (dx, dy) in {"x": (1, 0), "y": (0, 1), "xx": (2, 0), "yy": (0, 2),
                                 "xy": (1, 1)}.items()}
        s1, s2 = sigma / 8.0, sigma * sigma / 4.0  # Sobel gains; scale-normalised derivatives
        energies = []
        for c, s in zip(cos, sin):
            d1 = s1 * (c * d["x"] + s * d["y"])
            d2 = s2 * (c * c * d["xx"] + 2.0 * c * s * d["xy"] + s * s * d["yy"])
            energies.append(np.sqrt(d1 * d1 + d2 * d2))
        channels.append(np.stack(energies, -1))
        channels.append(np.abs(s2 * (d["xx"] + d["yy"]))[..., None])
    return np.concatenate(channels, -1)


def cell_descriptor(rgb: np.ndarray, patch: int = DINO_PATCH) -> np.ndarray:
    """float32 [h, w, 2 * (6 + 5 * len(SCALES_PX))]: per-cell colour/texture + 3x3 context.

    rgb: uint8 [H, W, 3]; (h, w) = ceil((H, W) / patch). Channels ~unit (fixed scales).
    """
    bank = pixel_filter_bank(rgb)
    pooled = area_pool(bank, feature_grid(bank.shape[:2], patch)).astype(np.float32)
    mean_lab, mean_sq = pooled[..., :3], pooled[..., 3:6]
    std_lab = np.sqrt(np.maximum(mean_sq - mean_lab ** 2, 0.0))
    n_orient = len(ORIENTATIONS)
    texture = pooled[..., 6:].reshape(*pooled.shape[:2], len(SCALES_PX), n_orient + 1)
    desc = np.concatenate([mean_lab / LAB_SCALE, std_lab / LAB_STD_SCALE,
                           texture[..., :n_orient].reshape(*pooled.shape[:2], -1) / ENERGY_SCALE,
                           texture[..., n_orient] / LOG_SCALE], -1)
    context = cv2.blur(desc, (3, 3), borderType=cv2.BORDER_REFLECT)
    return np.concatenate([desc, context], -1).astype(np.float32)


def random_layer(in_dim: int, out_dim: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(W float32 [out_dim, in_dim], b float32 [out_dim]): the fixed projection of a seed."""
    rng = np.random.default_rng([int(seed), 7])
    weight = rng.standard_normal((out_dim, in_dim)) / np.sqrt(in_dim)
    bias = 0.5 * rng.standard_normal(out_dim)
    return weight.astype(np.float32), bias.astype(np.float32)


class PixelFeatures:
    """Feature model from the RGB image alone: a DINOv2 stand-in (see module docstring)."""

    def __init__(self, seed: int, *, dim: int = DINO_DIM, patch: int = DINO_PATCH):
        self.patch = int(patch)
        in_dim = 2 * (6 + 5 * len(SCALES_PX))
        self.weight, self.bias = random_layer(in_dim, int(dim), seed)

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict) -> "PixelFeatures":
        """Seeded by config.seed; takes no scene, so it cannot read labels, depth or meshes."""
        return cls(int(config.seed))

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> np.ndarray:
        """float32 [ceil(H/14), ceil(W/14), 384] tokens of rgb uint8 [H, W, 3]."""
        if rgb is None:
            raise ValueError(f"frame {name!r}: features.backend='simulated' computes features "
                             "from the RGB image, but got none")
        z = cell_descriptor(rgb, self.patch)
        h = z @ self.weight.T + self.bias
        return (np.maximum(h, 0.0) / np.sqrt(self.weight.shape[0])).astype(np.float32)
