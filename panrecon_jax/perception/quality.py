"""Frame-level quality of raw 2D labels against ground truth (the simulated-preset calibration).

Protocol: each frame's labels are scored against its GT in prompt ids (GT classes missing
from the prompt list count as void), GT void excluded, a predicted 0 (unknown) on a labelled
pixel is a miss. `miou`, `macc`: per-frame mIoU / mAcc (over the classes present in that
frame's GT), averaged over frames. `pq`: per-frame PQ (Panoptic Lifting protocol, IoU > 0.5;
ids are per-frame before association), averaged over frames. `miou_pooled`, `macc_pooled`:
from the confusion summed over all frames (dominated by rare large errors, e.g. one wall
called ceiling, so noisier across seeds). `mcov`, `mcov_class` ({class id: value}): each GT
thing instance in each frame scored by its best IoU with any mask of the frame (the eval's
mCov, evaluation/instance.py, with the frame as the unit), averaged over all instance-frames:
how much of the thin things the per-frame masks give the association to work with. All
values in [0, 1].
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.evaluation.instance import (class_ious, class_means, coverage,
                                              gt_instance_classes)
from panrecon_jax.evaluation.panoptic import panoptic_quality
from panrecon_jax.evaluation.semantic import confusion, miou_macc
from panrecon_jax.perception.label_prep import prepare_labels
from panrecon_jax.perception.labels import FrameLabels
from panrecon_jax.perception.simulated_masks import SimulatedMasks


def frame_quality(labels: Sequence[FrameLabels], gt_semantic: Sequence[np.ndarray],
                  gt_instance: Sequence[np.ndarray], registry: ClassRegistry) -> dict:
    """dict(miou, macc, pq, miou_pooled, macc_pooled, frames) of labels vs GT (module docstring).

    gt_semantic: per frame int [H, W] in prompt ids (0 = void); gt_instance: int [H, W].
    """
    if not (len(labels) == len(gt_semantic) == len(gt_instance)) or not labels:
        raise ValueError(f"need as many GT frames as label frames (>= 1), got {len(labels)}, "
                         f"{len(gt_semantic)}, {len(gt_instance)}")
    c = registry.num_classes
    total = np.zeros((c + 1, c + 1), np.int64)
    per_frame = []  # (miou, macc, pq) of frames with labelled GT
    thing = registry.thing_mask()
    covered: list[tuple[int, float]] = []  # (class, best IoU) of every GT thing instance-frame
    for lab, gs, gi in zip(labels, gt_semantic, gt_instance):
        conf = confusion(lab.semantic, gs, c)
        total += conf
        if conf[1:].sum():
            sem = miou_macc(conf)
            pq = panoptic_quality(lab.semantic, lab.instance, gs, gi, thing_mask=thing)["pq"]
            per_frame.append((sem["miou"], sem["macc"], pq))
        gs = np.asarray(gs, np.int64)
        things = np.where(thing[gs], np.asarray(gi, np.int64), 0)
        covered += class_ious(coverage(lab.instance, things), gt_instance_classes(things, gs))
    if not per_frame:
        raise ValueError("no frame has labelled ground truth in the prompt classes")
    miou, macc, pq = np.mean(per_frame, axis=0)
    pooled = miou_macc(total)
    return dict(miou=float(miou), macc=float(macc), pq=float(pq), miou_pooled=pooled["miou"],
                macc_pooled=pooled["macc"], frames=len(per_frame),
                mcov=float(np.mean([iou for _, iou in covered])) if covered else float("nan"),
                mcov_class=class_means(covered))


def simulated_quality(scene, config, preset: str) -> tuple[dict, list[FrameLabels], list]:
    """(frame_quality of the simulated masks under `preset`, the labels, the GT pairs)."""
    config = config.copy_and_resolve_references()
    config.perception.simulated.preset = preset
    model = SimulatedMasks(scene, config)
    labels, truth = [], []
    for i, name in enumerate(scene.names):
        labels.append(prepare_labels(model(None, i, name), model.registry,
                                     (scene.height, scene.width)))
        truth.append(model.true_labels(i))
    quality = frame_quality(labels, [t[0] for t in truth], [t[1] for t in truth], model.registry)
    return quality, labels, truth
