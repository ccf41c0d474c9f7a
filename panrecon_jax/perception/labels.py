"""Per-frame 2D labels: the contract between perception, association and stage 2.

A frame's labels after label preparation: every pixel has at most one instance (the
highest-scoring mask wins), a semantic id (0 = unknown) and, for thing pixels, a per-frame
instance id 1..M (0 = none or stuff). Ids are random per frame before association and
global (1..N) after it.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class FrameLabels:
    """Labels of one frame (see module docstring)."""

    semantic: np.ndarray  # uint16 [H, W], 0 = unknown, 1..C class ids
    instance: np.ndarray  # uint16 [H, W], 0 = none or stuff, 1..M instance ids
    instance_class: np.ndarray  # int32 [M + 1], class id of each instance id (index 0 = 0)
    instance_score: np.ndarray  # float32 [M + 1], detection score (index 0 = 0)

    def __post_init__(self):
        self.semantic = np.asarray(self.semantic, np.uint16)
        self.instance = np.asarray(self.instance, np.uint16)
        self.instance_class = np.asarray(self.instance_class, np.int32)
        self.instance_score = np.asarray(self.instance_score, np.float32)
        if self.semantic.shape != self.instance.shape or self.semantic.ndim != 2:
            raise ValueError(f"semantic {self.semantic.shape} and instance {self.instance.shape} "
                             "maps must be the same [H, W]")
        m = self.instance_class.shape[0] - 1
        if self.instance_score.shape != (m + 1,):
            raise ValueError(f"instance_score must be [{m + 1}], got {self.instance_score.shape}")
        if self.instance.size and int(self.instance.max()) > m:
            raise ValueError(f"instance map has id {int(self.instance.max())} but only {m} "
                             "instances have a class")

    @property
    def num_instances(self) -> int:
        return int(self.instance_class.shape[0] - 1)
