"""The label-propagation check (issue 6): a class never labelled in half a room, stage 2 vs 3D NN.

On a synthetic scene with ground truth, stage 2 is trained on the GT labels (remapped to the
config's classes) except that one thing class is unknown (0) in every frame wherever its
pixels back-project beyond the middle of the GT mesh's bounding box along one axis, so those
objects are never labelled anywhere. Features are those the perception stage would give
(config.perception.features.backend: `simulated` = the pixel-only DINOv2 stand-in, or
`oracle` = made from the GT ids, an upper bound that reads ground truth), built by the stage's
make_feature_model and PCA'd by its own reduction into <workdir>/perception/. Evaluated on
training views over the region's pixels (every `stride`-th row and column):
  propagated         the field's volume-rendered semantic argmax (as geometry.views.label_images)
  nearest_known      labelled pixels keep their label; unknown ones take the label of the
                     nearest labelled 3D point of any frame (evaluation.propagation)
Scores (evaluation.propagation.class_scores): hidden_acc, class_iou, acc.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import ml_collections
import numpy as np

from panrecon_jax.config import class_registry
from panrecon_jax.data.scene import Scene, SceneNorm
from panrecon_jax.evaluation import propagation as prop
from panrecon_jax.field import model
from panrecon_jax.field.rays import Rays, image_rays
from panrecon_jax.geometry.views import panoptic_from_probs
from panrecon_jax.perception.pixel_features import PixelFeatures
from panrecon_jax.perception.simulated_features import DINO_PATCH, OracleFeatures
from panrecon_jax.perception.stage import _reduce_features as reduce_features
from panrecon_jax.perception.stage import make_feature_model
from panrecon_jax.train import loop
from panrecon_jax.train.batcher import TrainData


@dataclasses.dataclass(frozen=True)
class HiddenRegion:
    """Which class is hidden where: beyond the GT mesh's box centre along `axis`."""

    class_name: str = "chair"
    axis: int = 0  # world x: the room's east half

    def threshold(self, scene: Scene) -> float:
        """Metres: the middle of the scene's GT mesh bounds along axis."""
        if scene.gt_mesh is None:
            raise ValueError(f"scene {scene.name!r} has no GT mesh to place the hidden region")
        lo, hi = np.asarray(scene.gt_mesh.bounds, np.float64)[:, self.axis]
        return float(0.5 * (lo + hi))


def perception_features(scene: Scene, config: ml_collections.ConfigDict, out: Path, *,
                        patch: int = DINO_PATCH) -> np.ndarray:
    """float16 [N, h, w, D]: every frame's features as the perception stage makes them.

    The model is the stage's (make_feature_model, config.perception.features.backend) and
    the PCA its reduction (one seeded fit over all frames' cells, perception.features.pca_dim),
    written to `out` (raw_features/, pca.npz, features.npy). `patch` is the ViT patch in
    pixels of these frames (the stage's is 14: pass less to keep a larger frame's grid when
    the frames are shrunk for a test); only the stand-ins, which compute the grid, take it.
    """
    backend = config.perception.features.backend
    feature_model = make_feature_model(scene, config)
    if not isinstance(feature_model, (PixelFeatures, OracleFeatures)):
        raise ValueError(f"perception.features.backend={backend!r}: the propagation check "
                         "computes features of the synthetic scene: use 'simulated' (pixels) "
                         "or 'oracle' (reads GT labels)")
    if int(config.perception.features.pca_dim) != int(config.field.feature_dim):
        raise ValueError(f"config.field.feature_dim={config.field.feature_dim} must equal "
                         f"config.perception.features.pca_dim={config.perception.features.pca_dim}")
    feature_model.patch = int(patch)  # both stand-ins pool to their `patch` grid at each call
    raw_dir = Path(out) / "raw_features"
    raw_dir.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(scene.names):
        feat = np.asarray(feature_model(np.asarray(scene.rgb[i]), i, name), np.float16)
        np.save(raw_dir / f"{name}.npy", feat)  # float16, as the stage stores them
    reduce_features(Path(out), list(scene.names), config.perception.features, int(config.seed))
    return np.load(Path(out) / "features.npy")


def render_pixel_labels(params: dict, scene: Scene, norm: SceneNorm, field_cfg,
                        thing_mask: np.ndarray, frames: np.ndarray, pixels: np.ndarray, *,
                        chunk: int = 4096) -> np.ndarray:
    """int32 [P] rendered semantic argmax at pixels (frame frames [P], flat index v * W + u [P]).

    The rays and the jitted renderer are label_images' (image_rays, model.ray_renderer), in
    fixed chunks, so a pixel gets exactly the label its full rendered image would give.
    """
    frames, pixels = np.asarray(frames, np.int64), np.asarray(pixels, np.int64)
    origin, direction = np.zeros((len(pixels), 3), np.float32), np.zeros((len(pixels), 3),
                                                                         np.float32)
    for f in np.unique(frames):
        rays = image_rays(scene.K[f], scene.c2w[f], scene.height, scene.width, norm.center,
                          float(norm.scale))
        sel = frames == f
        origin[sel] = np.asarray(rays.origin)[pixels[sel]]
        direction[sel] = np.asarray(rays.direction)[pixels[sel]]
    n = len(pixels)
    pad = (-n) % chunk
    origin = np.pad(origin, ((0, pad), (0, 0)), mode="edge")
    direction = np.pad(direction, ((0, pad), (0, 0)), mode="edge")
    fn = model.ray_renderer(field_cfg, labels=True)
    scale = np.float32(norm.scale)
    probs = [jax.device_get(fn(params, Rays(origin[i:i + chunk], direction[i:i + chunk],
                                            np.zeros(chunk, np.float32), scale)))["semantic"]
             for i in range(0, n + pad, chunk)]
    return panoptic_from_probs(np.concatenate(probs)[:n], None, thing_mask)[0]


def compare_propagation(config: ml_collections.ConfigDict, scene: Scene, workdir: str | Path,
                        *, region: HiddenRegion = HiddenRegion(), patch: int = DINO_PATCH,
                        stride: int = 1, progress: bool = False) -> dict:
    """Train stage 2 with `region`'s class hidden and score it against nearest-known filling.

    scene: a synthetic Scene with GT labels and mesh (data.synthetic.make_synthetic_scene).
    Stage 2 starts from a stage-1 field trained first in workdir/stage1 when
    config.train.stage2_init == 'stage1', else from scratch. Returns {'propagated': scores,
    'nearest_known': scores, 'pixels': counts, 'seconds': timings, 'features': the backend
    and whether it reads ground truth} (scores: class_scores).
    """
    t0 = time.perf_counter()
    registry = class_registry(config)
    if not scene.has_labels or scene.classes is None:
        raise ValueError(f"scene {scene.name!r}: the propagation check needs GT labels")
    class_id = registry.id_of(region.class_name)
    if not class_id or not registry.thing_mask()[class_id]:
        raise ValueError(f"HiddenRegion.class_name={region.class_name!r} must be a thing class "
                         f"of config.data.classes {registry.names}")
    gt = registry.remap_table(scene.classes)[np.asarray(scene.semantic[:], np.int64)]
    gt = gt.astype(np.uint16)
    inst = np.where(registry.thing_mask()[gt], np.asarray(scene.instance[:]), 0)
    points = prop.pixel_points(np.asarray(scene.depth[:], np.float32), scene.K, scene.c2w)
    inside = prop.half_space(points, axis=region.axis, threshold=region.threshold(scene))
    semantic, instance, hidden = prop.hide_class(gt, inst.astype(np.uint16), inside,
                                                 class_id=class_id)
    workdir = Path(workdir)
    features = perception_features(scene, config, workdir / "perception", patch=patch)
    data = TrainData.from_scene(scene).with_labels(semantic, instance, features)
    norm = scene.normalization(trim=float(config.data.box_trim_percent))
    t_data = time.perf_counter()
    init = None
    if config.train.stage2_init == "stage1":
        init = loop.train(config, 1, data, norm, workdir / "stage1", progress=progress)
    params = loop.train(config, 2, data, norm, workdir / "stage2", init_params=init,
                        progress=progress)
    t_train = time.perf_counter()
    grid = np.zeros(inside.shape[1:], bool)
    grid[::stride, ::stride] = True
    evaluated = inside & grid[None]
    frames, rows, cols = np.nonzero(evaluated)
    pred = render_pixel_labels(params, scene, norm, config.field, registry.thing_mask(), frames,
                               rows * scene.width + cols)
    truth, was_hidden = gt[evaluated].astype(np.int64), hidden[evaluated]
    known = semantic[evaluated].astype(np.int64)
    fill = known.copy()
    fill[known == 0] = prop.nearest_known_labels(points, semantic, points[evaluated][known == 0])
    return {"propagated": prop.class_scores(pred, truth, was_hidden, class_id=class_id),
            "nearest_known": prop.class_scores(fill, truth, was_hidden, class_id=class_id),
            "pixels": {"evaluated": int(evaluated.sum()), "hidden": int(was_hidden.sum()),
                       "hidden_all": int(hidden.sum()),
                       "labelled_class": int((semantic == class_id).sum())},
            "features": {"backend": str(config.perception.features.backend),
                         "reads_ground_truth": config.perception.features.backend == "oracle",
                         "patch": int(patch)},
            "seconds": {"data": t_data - t0, "train": t_train - t_data,
                        "render": time.perf_counter() - t_train}}
