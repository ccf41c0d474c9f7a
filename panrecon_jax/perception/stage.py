"""The perception stage over a workdir: run the configured backends, store, resume, load.

Layout of <workdir>/perception/ (frame files in the `precomputed` format, see that module):

    <name>.semantic.png, <name>.instance.png   uint16 [H, W] labels of each frame
    <name>.json                                {"instances": [{id, class_id, class, score}]};
                                               written last: the frame is complete
    overlays/<name>.png                        rgb blended with class colours, outlines
    raw_features/<name>.npy                    float16 [h, w, c] backend features (until the
                                               PCA is done; kept with features.keep_raw)
    pca.npz                                    mean [c], components [D, c], explained_*
    features.npy                               float16 [N, h, w, D] PCA-reduced, low-res,
                                               frames in done.json order
    run.json                                   config hash of the outputs being written
    done.json                                  {frames, config_hash, classes, feature_shape,
                                               pca_explained}: written last, stage complete

A re-run with the same config skips frames whose JSON exists and whose files check out
(`stored_frame_problem`: resume after a kill; a damaged file is recomputed, with a log line);
a changed config (data, perception, seed) discards the old outputs first.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Sequence

import ml_collections
import numpy as np
from tqdm import tqdm

from panrecon_jax.config import class_registry
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene
from panrecon_jax.streaming import LazySequence, save_npy_frames
from panrecon_jax.perception.features import PCA, fit_pca, sample_cells
from panrecon_jax.perception.label_prep import FeatureModel, MaskModel, prepare_labels
from panrecon_jax.perception.labels import FrameLabels
from panrecon_jax.perception.overlay import overlay
from panrecon_jax.perception.precomputed import (PrecomputedFeatures, PrecomputedMasks,
                                                 frame_paths, read_frame_labels,
                                                 write_frame_labels)
from panrecon_jax.workdir import (atomic_path, load_npz, read_json, save_npz, write_json,
                                  write_png)

MASK_BACKENDS = ("simulated", "precomputed", "onnx")
FEATURE_BACKENDS = ("simulated", "oracle", "precomputed", "onnx", "none")


def prompt_registry(config: ml_collections.ConfigDict) -> ClassRegistry:
    """The prompt list as a registry; a bad list is an error that names config.data.classes."""
    try:
        return class_registry(config)
    except ValueError as e:
        raise ValueError(f"config.data.classes (the prompt list): {e}") from None


def make_mask_model(scene: Scene, config: ml_collections.ConfigDict) -> MaskModel:
    """The mask model named by config.perception.masks.backend."""
    backend = config.perception.masks.backend
    if backend == "simulated":
        from panrecon_jax.perception.simulated_masks import SimulatedMasks
        return SimulatedMasks(scene, config)
    if backend == "precomputed":
        return PrecomputedMasks(config.perception.precomputed.path, prompt_registry(config))
    if backend == "onnx":
        from panrecon_jax.perception.grounded_sam import GroundedSAM
        return GroundedSAM.from_config(config)
    raise ValueError(f"perception.masks.backend must be one of {MASK_BACKENDS}, got {backend!r}")


def make_feature_model(scene: Scene, config: ml_collections.ConfigDict) -> FeatureModel | None:
    """The feature model named by config.perception.features.backend (None for 'none')."""
    backend = config.perception.features.backend
    if backend == "none":
        return None
    if backend == "simulated":  # from the RGB image alone
        from panrecon_jax.perception.pixel_features import PixelFeatures
        return PixelFeatures.from_config(config)
    if backend == "oracle":  # reads ground-truth labels: never a benchmark
        from panrecon_jax.perception.simulated_features import OracleFeatures
        return OracleFeatures(scene, config)
    if backend == "precomputed":
        return PrecomputedFeatures(config.perception.precomputed.path)
    if backend == "onnx":
        from panrecon_jax.perception.dinov2 import DINOv2
        return DINOv2.from_config(config)
    raise ValueError(f"perception.features.backend must be one of {FEATURE_BACKENDS}, got "
                     f"{backend!r}")


def frame_labels(model: MaskModel, rgb: np.ndarray, index: int, name: str,
                 registry: ClassRegistry) -> FrameLabels:
    """Labels of one frame: label preparation over the model's detections."""
    if isinstance(model, PrecomputedMasks):
        return model.frame_labels(rgb, index, name)
    return prepare_labels(model(rgb, index, name), registry, np.shape(rgb)[:2])


def config_hash(config: ml_collections.ConfigDict) -> str:
    """sha256 (16 hex) of what the outputs depend on: data, perception, seed."""
    blob = json.dumps({"data": config.data.to_dict(), "perception": config.perception.to_dict(),
                       "seed": config.seed}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _clear(out: Path) -> None:
    """Remove this stage's outputs (only the files it writes) before a changed-config run."""
    for path in out.glob("*"):
        if path.is_file() and (path.name.endswith((".semantic.png", ".instance.png", ".json"))
                               or path.name in ("pca.npz", "features.npy")):
            path.unlink()
    for sub in ("overlays", "raw_features"):
        shutil.rmtree(out / sub, ignore_errors=True)


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, array)


def run_perception(scene: Scene, config: ml_collections.ConfigDict,
                   workdir: str | Path) -> dict:
    """Labels (and PCA features) of every frame into <workdir>/perception/; returns done.json."""
    registry = prompt_registry(config)
    out = Path(workdir) / "perception"
    digest = config_hash(config)
    done_path = out / "done.json"
    if done_path.is_file():
        done = read_json(done_path)
        if done.get("config_hash") == digest and done.get("frames") == list(scene.names):
            return done
    out.mkdir(parents=True, exist_ok=True)
    run_path = out / "run.json"
    if not run_path.is_file() or read_json(run_path).get("config_hash") != digest:
        _clear(out)
        done_path.unlink(missing_ok=True)
        write_json(run_path, {"config_hash": digest})
    done_path.unlink(missing_ok=True)
    mask_model = make_mask_model(scene, config)
    feature_model = make_feature_model(scene, config)
    pcfg = config.perception
    raw_dir = out / "raw_features"
    for i, name in enumerate(tqdm(scene.names, desc="perception", disable=None)):
        paths = frame_paths(out, name)
        raw_path = raw_dir / f"{name}.npy"
        if paths["json"].is_file():
            problem = stored_frame_problem(out, name, registry, (scene.height, scene.width),
                                           raw_path if feature_model is not None else None,
                                           bool(pcfg.overlays))
            if problem is None:
                continue
            tqdm.write(f"  perception: recomputing frame {name!r}: {problem}")
            paths["json"].unlink()  # the JSON marks a complete frame: not until rewritten
        rgb = np.asarray(scene.rgb[i])
        labels = frame_labels(mask_model, rgb, i, name, registry)
        if feature_model is not None:
            feat = np.asarray(feature_model(rgb, i, name))
            if feat.ndim != 3 or not np.isfinite(feat).all():
                raise ValueError(f"frame {name!r}: features must be finite float [h, w, c], got "
                                 f"{feat.dtype} {feat.shape}")
            _save_npy(raw_path, feat.astype(np.float16))
        if pcfg.overlays:
            write_png(out / "overlays" / f"{name}.png",
                      overlay(rgb, labels, registry, alpha=float(pcfg.overlay_alpha)))
        write_frame_labels(out, name, labels, registry)
    done = {"frames": list(scene.names), "config_hash": digest, "classes": registry.to_json(),
            "feature_shape": None, "pca_explained": None}
    if feature_model is not None:
        pca, shape = _reduce_features(out, scene.names, pcfg.features, int(config.seed))
        done["feature_shape"] = list(shape)
        done["pca_explained"] = float(pca.explained_ratio.sum())
    write_json(done_path, done)
    if feature_model is not None and not pcfg.features.keep_raw:
        shutil.rmtree(raw_dir, ignore_errors=True)
    return done


def stored_frame_problem(out: Path, name: str, registry: ClassRegistry, hw: tuple[int, int],
                         raw_path: Path | None, overlays: bool) -> str | None:
    """Why a frame a killed run left (its JSON exists) cannot be trusted, or None if it can.

    Decodes both label PNGs and checks their size (hw = (H, W)) and ids against the JSON
    (read_frame_labels); the raw features' .npy header against its file size (memory-mapped,
    not read) and the overlay's PNG end marker: a few ms a frame, far below its recompute.
    """
    from panrecon_jax.data.readers import image_header

    paths = frame_paths(out, name)
    if not paths["semantic"].is_file():
        return f"{paths['semantic']} is missing"
    try:
        read_frame_labels(out, name, registry, hw)
        if raw_path is not None:
            feat = np.load(raw_path, mmap_mode="r")
            if feat.ndim != 3 or feat.dtype != np.float16:
                return f"{raw_path}: expected float16 [h, w, c], got {feat.dtype} {feat.shape}"
        if overlays and not image_header(out / "overlays" / f"{name}.png").complete:
            return f"{out / 'overlays' / f'{name}.png'}: truncated PNG"
    except (OSError, ValueError) as e:  # unreadable, truncated, wrong size, ids not listed
        return str(e)
    return None


def _reduce_features(out: Path, names: Sequence[str], fcfg: ml_collections.ConfigDict,
                     seed: int) -> tuple[PCA, tuple[int, ...]]:
    """Fit one PCA on a seeded sample of all frames' cells; write pca.npz and features.npy."""
    raw = [out / "raw_features" / f"{n}.npy" for n in names]
    shapes = [np.load(p, mmap_mode="r").shape for p in raw]
    if len(set(shapes)) != 1:
        bad = next(n for n, s in zip(names, shapes) if s != shapes[0])
        raise ValueError(f"feature maps differ in shape: frame {names[0]!r} {shapes[0]}, frame "
                         f"{bad!r} {shapes[names.index(bad)]}; every frame needs one [h, w, c]")
    h, w, c = shapes[0]
    picks = sample_cells(np.full(len(names), h * w), int(fcfg.pca_samples),
                         np.random.default_rng([seed, 5]))
    samples = np.concatenate([np.load(p).reshape(h * w, c)[k] for p, k in zip(raw, picks)])
    pca = fit_pca(samples.astype(np.float32), int(fcfg.pca_dim))
    save_npz(out / "pca.npz", **pca.to_arrays())
    shape = save_npy_frames(out / "features.npy", len(raw),  # a frame at a time
                            lambda k: pca.transform(np.load(raw[k])).astype(np.float16),
                            np.float16)
    return pca, shape


def load_perception(workdir: str | Path, names: Sequence[str] | None = None, *,
                    lazy: bool = False) -> tuple[Sequence[FrameLabels], np.ndarray | None]:
    """(labels per frame, features float16 [N, h, w, D] or None) of a completed stage.

    names: frames to load, in this order (default: all, in done.json order). lazy: labels
    read from disk when indexed (streaming.LazySequence) and the features memory-mapped where
    `names` is done.json's order (a long scene's frames are never all in memory).
    """
    out = Path(workdir) / "perception"
    done_path = out / "done.json"
    if not done_path.is_file():
        raise FileNotFoundError(f"{done_path}: perception stage not complete in {out} (run "
                                "experiments/segment.py or the pipeline's perception stage)")
    done = read_json(done_path)
    registry = ClassRegistry.from_json(done["classes"])
    frames = list(done["frames"])
    names = frames if names is None else [str(n) for n in names]
    index = {n: k for k, n in enumerate(frames)}
    missing = [n for n in names if n not in index]
    if missing:
        raise KeyError(f"{done_path}: frames {missing[:10]} were not processed by perception")
    labels = LazySequence(len(names), lambda k: read_frame_labels(out, names[k], registry))
    if not lazy:
        labels = list(labels)
    if done.get("feature_shape") is None:
        return labels, None
    feats = np.load(out / "features.npy", mmap_mode="r")
    if list(feats.shape) != list(done["feature_shape"]):
        raise ValueError(f"{out / 'features.npy'}: shape {feats.shape} != "
                         f"{done['feature_shape']} recorded in done.json")
    if lazy and names == frames:
        return labels, feats
    return labels, np.asarray(feats[[index[n] for n in names]])


def load_pca(workdir: str | Path) -> PCA:
    """The PCA basis fitted by the stage (pca.npz)."""
    return PCA.from_arrays(load_npz(Path(workdir) / "perception" / "pca.npz"))
