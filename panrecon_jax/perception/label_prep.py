"""Label preparation: overlapping scored masks of one frame -> `FrameLabels` (paper III-A).

Every mask model (simulated, precomputed, onnx) returns a list of `Detection`s per frame:
a bool mask [H, W], a prompt class id (1..C of the registry, see
`ClassRegistry.class_of_prompt`) and a score. Masks may overlap. The paper: "When pixels are
labeled with more than one instance, we assign them the label with the highest score. We
group the instances with the same class into semantic masks", and stuff classes carry no
instance. Instance ids are handed out 1..M in detection order, so a model that wants random
per-frame ids shuffles its detections.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence

import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.perception.labels import FrameLabels


@dataclasses.dataclass
class Detection:
    """One open-vocabulary instance mask."""

    mask: np.ndarray  # bool [H, W]
    class_id: int  # 1..C in the prompt registry
    score: float  # detection confidence in [0, 1]
    phrase: str = ""  # the detector's phrase (for logs and the frame JSON)


class MaskModel(Protocol):
    """Per frame: rgb uint8 [H, W, 3] and its index / name in the scene -> detections."""

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> list[Detection]: ...


class FeatureModel(Protocol):
    """Per frame: rgb uint8 [H, W, 3] -> float32 [h, w, c] dense features at low resolution.

    Feature cell (i, j) of an [h, w] map covers the image evenly: it is centred at pixel
    ((j + 0.5) * W / w - 0.5, (i + 0.5) * H / h - 0.5) (see `features.sample_features`).
    """

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> np.ndarray: ...


def prepare_labels(detections: Sequence[Detection], registry: ClassRegistry,
                   hw: tuple[int, int]) -> FrameLabels:
    """Highest score wins each pixel; thing winners get ids 1..M, stuff gives semantics only.

    hw: (H, W) of the frame. Detections that win no pixel (fully covered by better-scoring
    masks, or empty) get no id. Ids keep the detection order.
    """
    h, w = int(hw[0]), int(hw[1])
    c = registry.num_classes
    for k, det in enumerate(detections):
        if np.shape(det.mask) != (h, w):
            raise ValueError(f"detection {k}: mask shape {np.shape(det.mask)} != frame {(h, w)}")
        if not 1 <= int(det.class_id) <= c:
            raise ValueError(f"detection {k}: class id {det.class_id} outside 1..{c}")
        if not np.isfinite(det.score):
            raise ValueError(f"detection {k}: score {det.score} is not finite")
    k_all = len(detections)
    classes = np.array([int(d.class_id) for d in detections], np.int64)
    scores = np.array([float(d.score) for d in detections], np.float64)
    owner = np.full((h, w), -1, np.int64)
    # Paint in ascending score order (stable: on equal scores the earlier detection wins).
    for k in np.lexsort((-np.arange(k_all), scores)):
        owner[np.asarray(detections[k].mask, bool)] = k
    claimed = owner >= 0
    semantic = np.zeros((h, w), np.uint16)
    semantic[claimed] = classes[owner[claimed]]
    thing = registry.thing_mask()[classes] if k_all else np.zeros(0, bool)
    wins = np.bincount(owner[claimed], minlength=k_all) > 0
    keep = np.flatnonzero(wins & thing)
    new_id = np.zeros(k_all + 1, np.int64)  # index k + 1 for detection k, index 0 = no owner
    new_id[keep + 1] = np.arange(1, keep.size + 1)
    instance = new_id[owner + 1].astype(np.uint16)
    return FrameLabels(semantic=semantic, instance=instance,
                       instance_class=np.concatenate([[0], classes[keep]]).astype(np.int32),
                       instance_score=np.concatenate([[0.0], scores[keep]]).astype(np.float32))

