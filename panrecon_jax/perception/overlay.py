"""Colour overlays of per-frame labels: a quick look at what perception produced."""

from __future__ import annotations

import cv2
import numpy as np

from panrecon_jax.data.classes import ClassRegistry, instance_palette
from panrecon_jax.perception.labels import FrameLabels


def instance_edges(instance: np.ndarray) -> np.ndarray:
    """bool [H, W]: pixels of an instance (id > 0) whose 4-neighbour has another id."""
    inst = np.asarray(instance)
    edge = np.zeros(inst.shape, bool)
    dy = inst[1:] != inst[:-1]
    dx = inst[:, 1:] != inst[:, :-1]
    edge[1:] |= dy
    edge[:-1] |= dy
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    return edge & (inst > 0)


def overlay(rgb: np.ndarray, labels: FrameLabels, registry: ClassRegistry,
            *, alpha: float = 0.5) -> np.ndarray:
    """uint8 [H, W, 3]: rgb blended with class colours (unknown left as is), instance outlines.

    rgb: uint8 [H, W, 3]; outlines take each instance's palette colour.
    """
    rgb = np.asarray(rgb)
    if rgb.shape[:2] != labels.semantic.shape:
        raise ValueError(f"rgb {rgb.shape} and labels {labels.semantic.shape} differ in size")
    colors = registry.colors().astype(np.float32)[labels.semantic]
    known = (labels.semantic > 0)[..., None]
    out = np.where(known, (1 - alpha) * rgb.astype(np.float32) + alpha * colors,
                   rgb.astype(np.float32))
    edge = instance_edges(labels.instance)
    thick = max(1, round(labels.semantic.shape[0] / 240))
    if thick > 1:
        grown = cv2.dilate(labels.instance, np.ones((thick, thick), np.uint8))
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((thick, thick), np.uint8)).astype(bool)
        ids = np.where(labels.instance > 0, labels.instance, grown)
    else:
        ids = labels.instance
    palette = instance_palette(labels.num_instances + 1, seed=1).astype(np.float32)
    palette[0] = 255.0
    out[edge] = palette[ids[edge]]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)
