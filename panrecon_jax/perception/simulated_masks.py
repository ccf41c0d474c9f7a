"""The `simulated` mask model: Grounded-SAM's failure modes applied to ground-truth labels.

No weights can be downloaded here, so on synthetic scenes the open-vocabulary instance
masks are made from the ground truth by a seeded noise model (np.random.Generator from
config.seed and the frame index). Each failure mode the paper names or that Grounded-SAM
shows on ScanNet / KITTI-360 is one knob:

- partial labelling: classes missing from the prompt list stay unknown (by the registry's
  name remap); a stuff region (a connected piece of one stuff class) is left unlabelled with
  probability `stuff_miss`; pieces smaller than `min_region` of the frame are never detected.
- missed detections: a thing instance is missed with probability
  `miss_base + miss_small * exp(-area / SMALL_AREA) + miss_border * [cut by the border]`.
- class confusion: with probability `confusion` the class becomes a similar prompted class
  (`SIMILAR`: chair/sofa, table/cabinet, lamp/plant, car/truck, person/bicycle,
  road/sidewalk, ...); classes without a prompted partner are never confused.
- boundary noise: erosion or dilation by up to `boundary_px` pixels (at 240 rows, scaled
  with the frame) and jagged edges from a low-resolution noise field of amplitude `jagged`.
- over-segmentation: a thing instance is cut in two along a random line (`over_seg`);
  under-segmentation: two touching instances of one class become one mask (`under_seg`).
- false positives: Poisson(`false_pos`) blobs per frame with a random thing class.
- scores: higher for masks closer to their true region (IoU), lower for confused classes,
  with noise `score_noise`; in overlaps the better mask therefore tends to win.
- instance ids: the detection order is shuffled, so ids are random in every frame.

Preset values live in `PRESETS`; a config value >= 0 in config.perception.simulated
overrides the preset's (-1 = use the preset). Calibration (raw per-frame labels vs GT on the
default 100-frame synthetic room, frame-averaged mIoU, `experiments/perception_quality.py`):
easy 79, realistic 62 (target 55-65, Grounded-SAM on ScanNet), hard 37. The knobs were set
from the failure rates above and adjusted by hand between measurements; nothing in the
model looks at a metric.
"""

from __future__ import annotations

import cv2
import ml_collections
import numpy as np

from panrecon_jax.config import class_registry
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene
from panrecon_jax.perception.label_prep import Detection

SMALL_AREA = 0.01  # share of the frame below which instances get hard to detect (ours)
BASE_ROWS = 240  # boundary_px is given at this frame height and scaled to the real one

# Pairs of classes (by name) that an open-vocabulary detector confuses; symmetric.
SIMILAR = (
    ("chair", "sofa"), ("chair", "stool"), ("sofa", "bed"), ("sofa", "armchair"),
    ("table", "cabinet"), ("table", "desk"), ("cabinet", "box"), ("cabinet", "shelf"),
    ("lamp", "plant"), ("wall", "ceiling"), ("wall", "door"), ("floor", "rug"),
    ("car", "truck"), ("car", "van"), ("car", "bus"), ("person", "bicycle"),
    ("person", "rider"), ("bicycle", "motorcycle"), ("road", "sidewalk"),
    ("building", "wall"), ("vegetation", "terrain"), ("pole", "traffic sign"),
)

PRESETS = {
    "easy": dict(stuff_miss=0.05, min_region=0.002, miss_base=0.02, miss_small=0.15,
                 miss_border=0.05, confusion=0.03, boundary_px=1.0, jagged=0.1,
                 over_seg=0.02, under_seg=0.05, false_pos=0.1, score_noise=0.3),
    "realistic": dict(stuff_miss=0.2, min_region=0.005, miss_base=0.08, miss_small=0.45,
                      miss_border=0.15, confusion=0.06, boundary_px=2.5, jagged=0.3,
                      over_seg=0.08, under_seg=0.25, false_pos=0.6, score_noise=0.6),
    "hard": dict(stuff_miss=0.4, min_region=0.01, miss_base=0.15, miss_small=0.6,
                 miss_border=0.25, confusion=0.18, boundary_px=4.0, jagged=0.5,
                 over_seg=0.15, under_seg=0.4, false_pos=1.5, score_noise=0.9),
}
KNOBS = tuple(PRESETS["realistic"])


def resolve_params(sim: ml_collections.ConfigDict) -> dict[str, float]:
    """The preset named by sim.preset, with every config knob >= 0 taking precedence."""
    if sim.preset not in PRESETS:
        raise ValueError(f"perception.simulated.preset must be one of {sorted(PRESETS)}, "
                         f"got {sim.preset!r}")
    params = dict(PRESETS[sim.preset])
    for knob in KNOBS:
        value = sim.get(knob, -1.0)
        if value is not None and float(value) >= 0:
            params[knob] = float(value)
    return params


def similar_partners(registry: ClassRegistry) -> list[np.ndarray]:
    """Per prompt class id 0..C: int64 ids of its prompted look-alikes (by `SIMILAR`)."""
    out = [np.zeros(0, np.int64) for _ in range(registry.num_classes + 1)]
    for a, b in SIMILAR:
        ia, ib = registry.id_of(a), registry.id_of(b)
        if ia and ib:
            out[ia] = np.append(out[ia], ib)
            out[ib] = np.append(out[ib], ia)
    return out


def _regions(sem: np.ndarray, inst: np.ndarray, thing: np.ndarray, min_px: int):
    """(mask bool [H, W], class id, is_thing) per true region: thing instances, stuff pieces."""
    out = []
    is_thing_px = thing[sem] & (inst > 0)
    keys = np.unique(inst[is_thing_px]) if is_thing_px.any() else np.zeros(0, np.int64)
    for key in keys:
        m = is_thing_px & (inst == key)
        cls = np.bincount(sem[m]).argmax()
        out.append((m, int(cls), True))
    rest = (sem > 0) & ~is_thing_px
    for cls in np.unique(sem[rest]):
        n, comp, stats, _ = cv2.connectedComponentsWithStats(
            (rest & (sem == cls)).astype(np.uint8), connectivity=8)
        for k in np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_px) + 1:
            out.append((comp == k, int(cls), bool(thing[cls])))
    return out


def _touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _merge_touching(regions, p: float, rng: np.random.Generator):
    """Under-segmentation: merge random pairs of touching same-class thing instances."""
    things = [i for i, r in enumerate(regions) if r[2]]
    if p <= 0 or len(things) < 2:
        return regions
    kernel = np.ones((5, 5), np.uint8)
    grown = {i: cv2.dilate(regions[i][0].astype(np.uint8), kernel).astype(bool) for i in things}
    merged = dict()  # index -> index it was merged into
    pairs = [(a, b) for ai, a in enumerate(things) for b in things[ai + 1:]
             if regions[a][1] == regions[b][1] and (grown[a] & regions[b][0]).any()]
    for k in rng.permutation(len(pairs)):
        a, b = pairs[k]
        if a in merged or b in merged or rng.random() >= p:
            continue
        merged[b] = a
    out = [list(r) for r in regions]
    for b, a in merged.items():
        out[a][0] = out[a][0] | regions[b][0]
    return [tuple(r) for i, r in enumerate(out) if i not in merged]


def _split(mask: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Over-segmentation: cut a mask along a random line through its centroid."""
    ys, xs = np.nonzero(mask)
    angle = rng.uniform(0, np.pi)
    side = (xs - xs.mean()) * np.cos(angle) + (ys - ys.mean()) * np.sin(angle) > 0
    parts = []
    for s in (side, ~side):
        m = np.zeros_like(mask)
        m[ys[s], xs[s]] = True
        parts.append(m)
    if min(p.sum() for p in parts) < 0.15 * len(ys):
        return [mask]
    return parts


def _noisy_boundary(mask: np.ndarray, params: dict, rng: np.random.Generator) -> np.ndarray:
    """Erode or dilate by a random radius, then roughen the edge with a smooth noise field."""
    h, w = mask.shape
    r_max = params["boundary_px"] * h / BASE_ROWS
    r = int(round(rng.uniform(-r_max, r_max)))
    m = mask.astype(np.uint8)
    if r != 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(r) + 1, 2 * abs(r) + 1))
        m = cv2.dilate(m, kernel) if r > 0 else cv2.erode(m, kernel)
    if params["jagged"] > 0 and m.any():
        soft = cv2.GaussianBlur(m.astype(np.float32), (0, 0), max(1.0, 3.0 * h / BASE_ROWS))
        cell = max(4, h // 24)
        coarse = rng.standard_normal((h // cell + 2, w // cell + 2)).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        band = 4.0 * soft * (1.0 - soft)  # 1 on the edge, 0 far from it: no stray blobs
        return soft + params["jagged"] * band * field > 0.5
    return m.astype(bool)


def _blob(hw: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A false-positive region: a random ellipse of 0.2-5% of the frame."""
    h, w = hw
    area = np.exp(rng.uniform(np.log(0.002), np.log(0.05))) * h * w
    aspect = np.exp(rng.uniform(-0.7, 0.7))
    a, b = np.sqrt(area / np.pi * aspect), np.sqrt(area / np.pi / aspect)
    m = np.zeros(hw, np.uint8)
    cv2.ellipse(m, (int(rng.uniform(0, w)), int(rng.uniform(0, h))), (int(a) + 1, int(b) + 1),
                float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return m.astype(bool)


def _score(quality: float, confused: bool, noise: float, rng: np.random.Generator) -> float:
    """Detector confidence in [0.3, 0.95]: rises with mask IoU, falls for a wrong class."""
    z = 5.0 * (quality - 0.6) - 1.0 * confused + noise * rng.standard_normal()
    return float(0.3 + 0.65 / (1.0 + np.exp(-z)))


def simulate_detections(sem: np.ndarray, inst: np.ndarray, registry: ClassRegistry,
                        params: dict, rng: np.random.Generator) -> list[Detection]:
    """Noisy detections from true labels (see module docstring); order (= ids) shuffled.

    sem: int [H, W] true classes already in prompt ids (0 = void or unprompted);
    inst: int [H, W] true instance ids (0 = none), any numbering.
    """
    sem = np.asarray(sem, np.int64)
    inst = np.asarray(inst, np.int64)
    hw = sem.shape
    npx = sem.size
    thing = registry.thing_mask()
    partners = similar_partners(registry)
    regions = _regions(sem, inst, thing, max(1, int(params["min_region"] * npx)))
    regions = _merge_touching(regions, params["under_seg"], rng)
    dets = []
    for mask, cls, is_thing in regions:
        area = mask.sum() / npx
        if is_thing:
            p_miss = (params["miss_base"] + params["miss_small"] * np.exp(-area / SMALL_AREA)
                      + params["miss_border"] * _touches_border(mask))
        else:
            p_miss = params["stuff_miss"]
        if rng.random() < p_miss:
            continue
        confused = partners[cls].size > 0 and rng.random() < params["confusion"]
        label = int(rng.choice(partners[cls])) if confused else cls
        pieces = _split(mask, rng) if is_thing and rng.random() < params["over_seg"] else [mask]
        for piece in pieces:
            noisy = _noisy_boundary(piece, params, rng)
            if not noisy.any():
                continue
            quality = (noisy & mask).sum() / (noisy | mask).sum()
            dets.append(Detection(noisy, label, _score(quality, confused, params["score_noise"],
                                                       rng), registry.names[label - 1]))
    thing_ids = np.flatnonzero(thing)
    for _ in range(rng.poisson(params["false_pos"]) if thing_ids.size else 0):
        blob = _noisy_boundary(_blob(hw, rng), params, rng)
        if blob.any():
            cls = int(rng.choice(thing_ids))
            dets.append(Detection(blob, cls, _score(0.0, False, params["score_noise"], rng),
                                  registry.names[cls - 1]))
    return [dets[k] for k in rng.permutation(len(dets))]


class SimulatedMasks:
    """Mask model over a synthetic scene's ground truth (see module docstring)."""

    def __init__(self, scene: Scene, config: ml_collections.ConfigDict):
        if not scene.has_labels:
            raise ValueError(f"perception.masks.backend='simulated' needs ground-truth labels, "
                             f"but scene {scene.name!r} has none; use 'precomputed' or 'onnx'")
        self.scene = scene
        self.registry = class_registry(config)
        self.params = resolve_params(config.perception.simulated)
        self.seed = int(config.seed)
        # GT ids -> prompt ids by class name (scene without its own registry: same ids)
        self.remap = (self.registry.remap_table(scene.classes) if scene.classes is not None
                      else np.arange(self.registry.num_classes + 1))

    def true_labels(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(semantic in prompt ids, instance) int64 [H, W] of frame `index`."""
        gt_sem = np.asarray(self.scene.semantic[index], np.int64)
        if gt_sem.size and gt_sem.max() >= len(self.remap):
            raise ValueError(f"scene {self.scene.name!r} frame {self.scene.names[index]!r}: "
                             f"semantic id {gt_sem.max()} outside its class registry")
        return self.remap[gt_sem], np.asarray(self.scene.instance[index], np.int64)

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> list[Detection]:
        sem, inst = self.true_labels(index)
        rng = np.random.default_rng([self.seed, int(index), 1])
        return simulate_detections(sem, inst, self.registry, self.params, rng)
