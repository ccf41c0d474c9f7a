"""The `oracle` DINOv2: 384-d patch features made from GROUND-TRUTH labels (not a benchmark).

An oracle, never a default: it reads the scene's ground-truth class and instance ids, so
anything that propagates labels through these features can read ground truth back where the
masks missed it. Use it only to isolate a downstream component from feature quality
(`features.backend=oracle`); the default `simulated` backend is the pixel-only stand-in in
`pixel_features`. Real DINOv2 (ViT-S/14) gives a 384-d token per 14 x 14 patch in which
pixels of one class look alike and similar classes lie close; this builds that from labels:

    f(x) = e[class(x)] + instance_scale * o[instance(x)]
           + noise * (smooth class-mixing field @ e / sqrt(C+1) + 0.5 * smooth isotropic field)

- class embeddings e [C+1, 384], unit norm, seeded from config.seed: classes in
  `simulated_masks.SIMILAR` share components, so look-alikes have cosine ~ `similarity`;
- instance offsets o: a seeded unit vector per ground-truth instance id, the same in every
  frame (one object looks the same from every view);
- noise: smooth random fields (a coarse grid upsampled bilinearly, new in every frame), part
  of it mixing in other classes' embeddings so that errors go towards other classes;
- f is computed per pixel and area-averaged into each cell of the ceil(H/14) x ceil(W/14)
  grid, so boundaries blur like ViT patches. Cell <-> pixel mapping: `features` module.
"""

from __future__ import annotations

import warnings

import ml_collections
import numpy as np

from panrecon_jax.config import class_registry
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene
from panrecon_jax.perception.features import area_pool, feature_grid
from panrecon_jax.perception.simulated_masks import SIMILAR

DINO_DIM = 384  # ViT-S/14 token width
DINO_PATCH = 14


def class_embeddings(registry: ClassRegistry, dim: int, similarity: float,
                     rng: np.random.Generator) -> np.ndarray:
    """float64 [C+1, dim] unit rows (row 0 = void/background); SIMILAR pairs share parts.

    e_c ~ b_c + s * sum of the partners' b, with s chosen so one pair has cosine `similarity`.
    """
    n = registry.num_classes + 1
    base = rng.standard_normal((n, dim)) / np.sqrt(dim)
    adj = np.zeros((n, n))
    for a, b in SIMILAR:
        ia, ib = registry.id_of(a), registry.id_of(b)
        if ia and ib:
            adj[ia, ib] = adj[ib, ia] = 1.0
    c = float(np.clip(similarity, 0.0, 0.99))
    s = (1.0 - np.sqrt(1.0 - c * c)) / c if c > 0 else 0.0  # 2s / (1 + s^2) = c
    emb = base + s * adj @ base
    return emb / np.linalg.norm(emb, axis=1, keepdims=True)


def _linear_weights(n_in: int, n_out: int) -> np.ndarray:
    """float64 [n_out, n_in]: bilinear upsampling with the even cell-centre mapping."""
    x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0, n_in - 1.0)
    x0 = np.minimum(np.floor(x).astype(int), max(n_in - 2, 0))
    x1 = np.minimum(x0 + 1, n_in - 1)
    f = x - x0
    w = np.zeros((n_out, n_in))
    np.add.at(w, (np.arange(n_out), x0), 1.0 - f)
    np.add.at(w, (np.arange(n_out), x1), f)
    return w


def smooth_field(hw: tuple[int, int], channels: int, rng: np.random.Generator,
                 *, cell: int = 3) -> np.ndarray:
    """float64 [h, w, channels], unit variance, correlated over ~`cell` feature cells."""
    h, w = hw
    gh, gw = max(2, -(-h // cell) + 1), max(2, -(-w // cell) + 1)
    coarse = rng.standard_normal((gh, gw, channels))
    field = np.einsum("ih,hwc,jw->ijc", _linear_weights(gh, h), coarse, _linear_weights(gw, w),
                      optimize=True)
    return field / np.sqrt(np.mean(field ** 2) + 1e-12)


def one_hot_pool(labels: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(ids int64 [K] present in labels [H, W], area fractions float64 [h, w, K] per cell)."""
    flat = np.asarray(labels, np.int64).reshape(-1)
    ids = np.flatnonzero(np.bincount(flat))  # label ids are small non-negative ints
    lut = np.zeros(ids[-1] + 1, np.int64)
    lut[ids] = np.arange(ids.size)
    onehot = np.zeros((flat.size, ids.size), np.float32)
    onehot[np.arange(flat.size), lut[flat]] = 1.0
    return ids, area_pool(onehot.reshape(*labels.shape, ids.size), hw)


def simulated_feature_map(sem: np.ndarray, inst: np.ndarray, emb: np.ndarray, offsets,
                          *, noise: float, instance_scale: float,
                          rng: np.random.Generator, patch: int = DINO_PATCH) -> np.ndarray:
    """float32 [ceil(H/patch), ceil(W/patch), dim] feature map of one frame.

    sem: int [H, W] ids indexing emb float [C+1, dim]; inst: int [H, W] (0 = none);
    offsets: callable(ids int64 [K]) -> float [K, dim], the instance offsets.
    """
    hw = feature_grid(sem.shape, patch)
    cls_ids, cls_frac = one_hot_pool(sem, hw)
    feat = cls_frac @ emb[cls_ids]
    if instance_scale > 0:
        inst_ids, inst_frac = one_hot_pool(inst, hw)
        off = np.asarray(offsets(inst_ids), np.float64) * (inst_ids > 0)[:, None]
        feat = feat + instance_scale * (inst_frac @ off)
    if noise > 0:
        mix = smooth_field(hw, emb.shape[0], rng) @ emb / np.sqrt(emb.shape[0])
        iso = smooth_field(hw, emb.shape[1], rng)
        feat = feat + noise * (mix + 0.5 * iso / np.sqrt(emb.shape[1]))  # norms ~1 and ~0.5
    return feat.astype(np.float32)


class OracleFeatures:
    """An oracle feature model: reads the scene's ground-truth labels (see module docstring)."""

    def __init__(self, scene: Scene, config: ml_collections.ConfigDict, *,
                 patch: int = DINO_PATCH):
        self.patch = int(patch)  # ViT patch, pixels (as PixelFeatures)
        if not scene.has_labels:
            raise ValueError(f"perception.features.backend='oracle' needs ground-truth "
                             f"labels, but scene {scene.name!r} has none; use 'simulated' "
                             "(from pixels), 'precomputed', 'onnx' or 'none'")
        warnings.warn(f"perception.features.backend='oracle': scene {scene.name!r} features "
                      "are made from ground-truth labels (an oracle, not a benchmark)",
                      stacklevel=2)
        sim = config.perception.simulated
        self.scene = scene
        self.seed = int(config.seed)
        self.noise = float(sim.feature_noise)
        self.instance_scale = float(sim.feature_instance)
        registry = scene.classes if scene.classes is not None else class_registry(config)
        self.emb = class_embeddings(registry, DINO_DIM, float(sim.feature_similarity),
                                    np.random.default_rng([self.seed, 2]))

    def offsets(self, ids: np.ndarray) -> np.ndarray:
        """float64 [K, 384]: unit offset per GT instance id, seeded by the id alone."""
        out = np.stack([np.random.default_rng([self.seed, 3, int(i)]).standard_normal(DINO_DIM)
                        for i in ids]) if len(ids) else np.zeros((0, DINO_DIM))
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> np.ndarray:
        sem = np.asarray(self.scene.semantic[index], np.int64)
        if sem.size and sem.max() >= self.emb.shape[0]:
            raise ValueError(f"scene {self.scene.name!r} frame {name!r}: semantic id "
                             f"{sem.max()} outside its class registry")
        inst = np.asarray(self.scene.instance[index], np.int64)
        return simulated_feature_map(sem, inst, self.emb, self.offsets, noise=self.noise,
                                     instance_scale=self.instance_scale,
                                     rng=np.random.default_rng([self.seed, int(index), 4]),
                                     patch=self.patch)
