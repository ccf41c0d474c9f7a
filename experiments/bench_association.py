"""Speed and memory of the association stage on a 300k-vertex mesh and 300 frames of 640x480.

Run:  python experiments/bench_association.py [--method graph|tracking] [--stride 1]
Prints one JSON object. Target: association end to end (superfaces to corrected labels,
files not included) <= 60 s and <= 4 GiB peak RSS on the 2-core CPU box.

Inputs are built here, not timed: the synthetic room's parts (panrecon_jax.data) meshed to
~300k vertices, ray-cast depth and GT masks on the room trajectory, turned into per-frame
labels with random ids, 10% missed masks and 5% wrong classes.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from panrecon_jax.association import associate  # noqa: E402
from panrecon_jax.config import load_config  # noqa: E402
from panrecon_jax.data import primitives as prim  # noqa: E402
from panrecon_jax.data import raycast  # noqa: E402
from panrecon_jax.data.classes import ClassRegistry  # noqa: E402
from panrecon_jax.data.synthetic_room import ROOM_CLASSES, room_layout, room_trajectory  # noqa: E402
from panrecon_jax.perception.labels import FrameLabels  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "base.py"


class PeakRSS:
    """Samples this process's resident memory every 10 ms while active (bytes)."""

    def __init__(self):
        self.proc = psutil.Process()
        self.peak = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.01):
            self.peak = max(self.peak, self.proc.memory_info().rss)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)


def noisy_labels(semantic: np.ndarray, instance: np.ndarray, thing: np.ndarray,
                 num_classes: int, rng: np.random.Generator) -> FrameLabels:
    """Per-frame labels from GT maps [H, W]: random ids, 10% missed, 5% wrong class."""
    inst = np.where(thing[semantic], instance, 0).astype(np.int64)
    ids = np.unique(inst[inst > 0])
    ids = ids[rng.random(ids.size) >= 0.1]
    lut = np.zeros(int(instance.max()) + 1, np.int64)
    lut[ids] = rng.permutation(ids.size) + 1
    local = lut[inst]
    cls_of = np.zeros(ids.size + 1, np.int32)
    first = np.zeros(int(instance.max()) + 1, np.int64)
    first[inst.reshape(-1)] = semantic.reshape(-1)  # class of each GT id (constant per id)
    cls_of[lut[ids]] = first[ids]
    wrong = rng.random(ids.size) < 0.05
    cls_of[lut[ids][wrong]] = rng.choice(np.flatnonzero(thing), int(wrong.sum()))
    missed = (inst > 0) & (local == 0)
    sem = np.where(local > 0, cls_of[local], np.where(missed, 0, semantic))
    score = np.r_[0.0, rng.uniform(0.4, 0.95, ids.size)].astype(np.float32)
    return FrameLabels(semantic=sem, instance=local, instance_class=cls_of, instance_score=score)


def build_inputs(num_vertices: int, num_frames: int, height: int, width: int, *,
                 noise_mm: float = 2.0, seed: int = 0):
    """(mesh, K, c2w, depth, labels, classes); the mesh's vertices get `noise_mm` of Gaussian
    noise so its normals are as rough as a reconstructed mesh's (many small superfaces)."""
    rng = np.random.default_rng(seed)
    classes = ClassRegistry.from_specs(ROOM_CLASSES)
    layout = room_layout(classes, rng)
    parts = prim.PartSet.pack(layout.parts)
    lo, hi = 0.01, 0.2  # bisect the edge length for the vertex count (count ~ 1 / edge^2)
    for _ in range(12):
        edge = np.sqrt(lo * hi)
        mesh = prim.labelled_mesh(parts, max_edge=edge)
        lo, hi = (edge, hi) if len(mesh.vertices) > num_vertices else (lo, edge)
        if abs(len(mesh.vertices) - num_vertices) < 0.05 * num_vertices:
            break
    mesh.vertices = mesh.vertices + rng.normal(0.0, noise_mm * 1e-3, mesh.vertices.shape)
    c2w = room_trajectory(num_frames, layout)
    K = raycast.intrinsics_from_fov(height, width, 70.0)
    depth = np.zeros((num_frames, height, width), np.float32)
    thing = classes.thing_mask()
    labels = []
    for f in range(num_frames):
        t, part, _ = raycast.cast(parts, K, c2w[f], height, width)
        hit = part >= 0
        depth[f] = np.where(hit, t, 0.0)
        sem = np.where(hit, parts.semantic[part], 0).astype(np.int64)
        inst = np.where(hit, parts.instance[part], 0).astype(np.int64)
        labels.append(noisy_labels(sem, inst, thing, classes.num_classes + 1, rng))
    return mesh, np.repeat(K[None], num_frames, 0), c2w, depth, labels, classes


def run_association_benchmark(*, num_vertices: int = 300_000, num_frames: int = 300,
                              height: int = 480, width: int = 640, method: str = "graph",
                              stride: int = 1, noise_mm: float = 2.0) -> dict:
    """Build the inputs, time `associate` once; seconds, GiB and the stage's own counts."""
    t0 = time.perf_counter()
    mesh, K, c2w, depth, labels, classes = build_inputs(num_vertices, num_frames, height, width,
                                                        noise_mm=noise_mm)
    setup_s = time.perf_counter() - t0
    cfg = load_config(str(CONFIG)).association
    cfg.method = method
    cfg.pixel_stride = stride
    rss_before = psutil.Process().memory_info().rss
    with PeakRSS() as mem:
        t0 = time.perf_counter()
        res = associate(mesh, K, c2w, depth, labels, classes, cfg)
        seconds = time.perf_counter() - t0
    return {"method": method, "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
            "frames": num_frames, "height": height, "width": width, "pixel_stride": stride,
            "noise_mm": noise_mm,
            "seconds": round(seconds, 2), "peak_rss_gib": round(mem.peak / 2**30, 3),
            "rss_before_gib": round(rss_before / 2**30, 3), "setup_s": round(setup_s, 1),
            "instances": res.num_instances, "cpu_count": psutil.cpu_count(),
            "stats": {k: (round(v, 2) if isinstance(v, float) else v)
                      for k, v in res.stats.items()}}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", default="graph", choices=("graph", "tracking"))
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--vertices", type=int, default=300_000)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--noise_mm", type=float, default=2.0, help="vertex noise (0: ideal mesh)")
    a = p.parse_args()
    print(json.dumps(run_association_benchmark(num_vertices=a.vertices, num_frames=a.frames,
                                               method=a.method, stride=a.stride,
                                               noise_mm=a.noise_mm), indent=1))


if __name__ == "__main__":
    main()
