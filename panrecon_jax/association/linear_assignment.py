"""Panoptic Lifting's baseline (Siddiqui et al. 2023): no 3D association, linear assignment.

The association stage passes perception's per-frame labels on unchanged (`per_frame_labels`:
per-frame instance ids 1..M on thing masks, semantic as perception gave it). Stage 2 then
trains the instance head on them directly: every step, each mask of the batch is matched to
one of the head's slots by the Hungarian algorithm, one-to-one within its frame, with cost
-mean predicted probability of the slot over the batch rays of the mask (`hungarian_slots`,
called on the host from the jitted step by jax.pure_callback, train/step.py), and the rays
take a cross-entropy to their matched slot. The contrastive baseline (contrastive.py) reads
the same per-frame labels.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from panrecon_jax.association.graph import thing_masks
from panrecon_jax.perception.labels import FrameLabels


def per_frame_labels(labels: Sequence[FrameLabels], thing: np.ndarray
                     ) -> tuple[list[FrameLabels], list[np.ndarray], int]:
    """(frames with per-frame thing ids kept and other ids 0, no-ignore masks, largest id M).

    thing bool [C + 1]. Every frame's instance_class / score table is [M + 1] of zeros, so
    one table fits all frames (store.py keeps one): per-frame ids are no global ids, so
    they have no class vote and no score (export/scannet.py then writes confidence 1.0).
    """
    top = max((lab.num_instances for lab in labels), default=0)
    out, ignore = [], []
    for lab in labels:
        keep = np.zeros(lab.num_instances + 1, bool)
        keep[thing_masks(lab, thing)] = True
        inst = np.where(keep[lab.instance], lab.instance, 0)
        out.append(FrameLabels(semantic=lab.semantic, instance=inst.astype(np.uint16),
                               instance_class=np.zeros(top + 1, np.int32),
                               instance_score=np.zeros(top + 1, np.float32)))
        ignore.append(np.zeros(lab.instance.shape, bool))
    return out, ignore, int(top)


def hungarian_slots(cost: np.ndarray, mask_frame: np.ndarray, mask_valid: np.ndarray
                    ) -> np.ndarray:
    """int32 [K]: the slot (1..I-1) matched to each mask, -1 for padding / unmatched masks.

    cost float [K, I]: -mean probability of slot i over the mask's rays (slot 0 = none is
    never matched); mask_frame int [K]; mask_valid bool [K]. Masks of one frame get distinct
    slots (a frame's instances are distinct objects); masks of different frames are matched
    independently, as their ids are unrelated.
    """
    cost = np.asarray(cost, np.float64)
    mask_frame = np.asarray(mask_frame)
    valid = np.asarray(mask_valid, bool)
    out = np.full(cost.shape[0], -1, np.int32)
    for f in np.unique(mask_frame[valid]):
        rows = np.flatnonzero(valid & (mask_frame == f))
        r, c = linear_sum_assignment(cost[rows][:, 1:])
        out[rows[r]] = c + 1
    return out


def slot_classes(semantic_logits: np.ndarray, instance_logits: np.ndarray,
                 thing: np.ndarray) -> np.ndarray:
    """int32 [I]: per instance slot, the majority semantic-head class of the vertices whose
    argmax it is, among vertices of a thing class (0: slot 0 and slots no such vertex takes).

    semantic_logits [V, C + 1], instance_logits [V, I] of the mesh vertices; thing [C + 1].
    """
    sem = np.argmax(semantic_logits, axis=-1)
    slot = np.argmax(instance_logits, axis=-1)
    on = np.asarray(thing, bool)[sem] & (slot > 0)
    n_slots, n_cls = np.shape(instance_logits)[-1], np.shape(semantic_logits)[-1]
    votes = np.bincount(slot[on] * n_cls + sem[on], minlength=n_slots * n_cls)
    votes = votes.reshape(n_slots, n_cls)
    cls = np.where(votes.max(1) > 0, votes.argmax(1), 0)
    cls[0] = 0
    return cls.astype(np.int32)
