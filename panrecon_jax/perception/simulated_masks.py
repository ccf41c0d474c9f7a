"""The `simulated` mask model: a stand-in for Grounded-SAM that fails per object, like it does.

No weights can be downloaded here, so on synthetic scenes the open-vocabulary instance
masks are made from the ground truth by a seeded noise model. It is a stand-in, not a
detector. Real open-vocabulary detectors fail per object: the chair they call a sofa is a
sofa from most views, the lamp they miss is missed again. So every failure mode has a
per-object part and a per-frame part (`persistence`, below), and multi-view voting cannot
average the errors away. Failure modes, one knob each (rate q):

- partial labelling: classes missing from the prompt list stay unknown (by the registry's
  name remap); a stuff region (a connected piece of one stuff class) is left unlabelled
  with q = `stuff_miss`; pieces smaller than `min_region` of the frame are never detected.
- missed things: q = `miss_base` + `miss_small` * exp(-area / SMALL_AREA) + `miss_border` *
  [cut by the border] + `miss_far` * min(1, median depth / FAR_DEPTH_M) + `miss_occluded` *
  (1 - visible share). The visible share is the object's pixels over its unoccluded
  footprint: the union of the convex hulls of its GT mesh parts (connected pieces),
  projected with K and the exact pose (1 without a GT mesh).
- class confusion: q = `confusion`; the class becomes one of its prompted look-alikes
  (`SIMILAR`: chair/sofa, table/cabinet, lamp/plant, car/truck, road/sidewalk, ...).
- bleeding: q = `bleed`; a thing mask spills into the neighbouring region of one class (the
  object's fixed preference among the classes around it), by BLEED_FRAC of its radius.
- boundary noise: erosion or dilation by up to `boundary_px` pixels (at 240 rows, scaled)
  and jagged edges from a low-resolution noise field of amplitude `jagged`.
- over-segmentation: a thing cut in two along a random line (q = `over_seg`);
  under-segmentation: two touching same-class things become one mask (q = `under_seg`).
- false positives: `false_pos` per frame on average, a random thing class each. The
  persistent share p of them are hallucinations anchored in the scene (`Anchors`: discs
  on the GT mesh's stuff surfaces, fixed class, detected whenever in view; as many anchors
  as give p * `false_pos` in view per frame); the rest, and all of them without a GT mesh,
  are Poisson blobs drawn per frame.
- instance ids: the detection order is shuffled, so ids are random in every frame.

Persistence (config.perception.simulated.persistence, p in [0, 1]): each object (a GT thing
instance, a stuff class, or a touching pair by its sorted GT ids) draws once, from
(config.seed, its key) alone, a latent uniform u_obj per mode, the look-alike it becomes
and its ranking of neighbour classes to bleed into. In each frame and mode, with probability
p the object uses its own u_obj, else a fresh uniform; the mode fires when u < q. The
marginal rate stays q (q of misses depends on the view), and at p = 1 an object that fires
does so in every view where q allows: the same wrong class, the same bleed, missed where its
odds are bad. At p = 0 every frame is independent. The boundary's erosion/dilation radius
and the over-segmentation flag follow the same rule (cut direction and jagged edges are
per frame).

Scores are the detector's belief, never the truth: logit = SCORE_OBJECT * confidence (the
object's latent normal mixed with a per-frame normal, correlation p across frames) +
`score_noise` * normal + SCORE_SIZE * (log10(area share) + 2) - SCORE_BORDER * [cut by the
border], area and cut of the emitted mask (what the detector outputs, after bleed, splits and
boundary noise; never the true region). Nothing in a score comes from the
mask's IoU with GT or from whether its class is right, so confidently wrong classes happen.
Every per-frame draw of an object comes from its own generator (seed, frame, key), so a
knob changes only what it controls.

Preset values live in `PRESETS`; a config value >= 0 in config.perception.simulated
overrides the preset's (-1 = use the preset). Calibration (raw per-frame labels vs GT on the
default 100-frame synthetic room at persistence 0.5, frame-averaged mIoU over seeds 0-2,
`experiments/perception_quality.py`, README "Simulated preset quality"): easy 82.4 ± 7.2,
realistic 63.1 ± 9.2 (target 55-65, Grounded-SAM on ScanNet), hard 39.3 ± 11.6; realistic at
persistence 0: 64.4 ± 3.2, at 1: 58.3 ± 14.5 (same marginal rates, more spread over seeds).
Knob values were set by hand between measurements; nothing in the model reads a metric.
"""

from __future__ import annotations

import dataclasses

import cv2
import ml_collections
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from panrecon_jax.config import class_registry
from panrecon_jax.data import camera
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene
from panrecon_jax.perception.label_prep import Detection

SMALL_AREA = 0.01  # share of the frame below which instances get hard to detect (ours)
BASE_ROWS = 240  # boundary_px is given at this frame height and scaled to the real one
FAR_DEPTH_M = 8.0  # median depth at which the distance term of a miss saturates (ours)
NEAR_M = 0.05  # mesh vertices nearer the camera plane are left out of the footprint
BLEED_FRAC = 0.5  # a bleeding mask grows by this share of its equivalent radius (ours)
BLEED_MAX_FRAC = 0.1  # ... by at most this share of the frame height (ours)
# Score logit weights (ours): the object's confidence, the detection's size, a border cut
SCORE_OBJECT, SCORE_SIZE, SCORE_BORDER = 1.0, 0.8, 0.5
# Object keys (kind, ids...): things by GT instance id, stuff (and thing pixels without an
# instance) by class, touching pairs by their sorted GT ids; FRAME keys frame-level draws.
THING, STUFF, PAIR, FRAME, ANCHOR = 1, 2, 3, 4, 5
# Persistent false positives (ours): hallucinations anchored on the GT mesh's stuff surfaces,
# discs of this radius range (m) facing the camera; visibility within this depth tolerance
ANCHOR_RADIUS_M = (0.1, 0.35)
ANCHOR_TOL_M = 0.1
ANCHOR_CANDIDATES, ANCHOR_FRAMES = 2000, 40  # sample sizes to measure how often one is seen
# Failure modes with a per-object part: one latent and one per-frame uniform each
MODES = ("miss", "confusion", "over_seg", "bleed", "under_seg", "boundary")
MODE = {name: k for k, name in enumerate(MODES)}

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
                 miss_border=0.05, miss_far=0.03, miss_occluded=0.1, confusion=0.03,
                 bleed=0.03, boundary_px=1.0, jagged=0.1, over_seg=0.02, under_seg=0.05,
                 false_pos=0.1, score_noise=0.3),
    "realistic": dict(stuff_miss=0.2, min_region=0.005, miss_base=0.08, miss_small=0.45,
                      miss_border=0.15, miss_far=0.1, miss_occluded=0.3, confusion=0.06,
                      bleed=0.1, boundary_px=2.5, jagged=0.3, over_seg=0.08, under_seg=0.25,
                      false_pos=0.6, score_noise=0.6),
    "hard": dict(stuff_miss=0.4, min_region=0.01, miss_base=0.15, miss_small=0.6,
                 miss_border=0.25, miss_far=0.2, miss_occluded=0.5, confusion=0.18,
                 bleed=0.2, boundary_px=4.0, jagged=0.5, over_seg=0.15, under_seg=0.4,
                 false_pos=1.5, score_noise=0.9),
}
KNOBS = tuple(PRESETS["realistic"])


def resolve_params(sim: ml_collections.ConfigDict) -> dict[str, float]:
    """The preset named by sim.preset, every config knob >= 0 taking precedence, + persistence."""
    if sim.preset not in PRESETS:
        raise ValueError(f"perception.simulated.preset must be one of {sorted(PRESETS)}, "
                         f"got {sim.preset!r}")
    params = dict(PRESETS[sim.preset])
    for knob in KNOBS:
        value = sim[knob]
        if value is not None and float(value) >= 0:
            params[knob] = float(value)
    persistence = float(sim.persistence)
    if not 0.0 <= persistence <= 1.0:
        raise ValueError(f"perception.simulated.persistence must be in [0, 1], got {persistence}")
    params["persistence"] = persistence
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


@dataclasses.dataclass(frozen=True)
class Habit:
    """What the detector does with one object whenever it sees it; drawn once per object."""

    u: np.ndarray  # float [len(MODES)]: mode m fires (when the habit is used) if u[m] < q
    pick: float  # uniform: which look-alike a confused object becomes
    bleed_rank: np.ndarray  # float [C + 1]: it bleeds into the neighbour class ranked highest
    confidence: float  # standard normal: how sure the detector is of this object


class DetectorDraws:
    """The model's randomness: habits from (seed, object key), frames' from (seed, frame, key)."""

    def __init__(self, seed: int, num_classes: int):
        self.seed, self.num_classes = int(seed), int(num_classes)
        self._habits: dict[tuple, Habit] = {}

    def habit(self, key: tuple[int, ...]) -> Habit:
        if key not in self._habits:
            rng = np.random.default_rng([self.seed, 7, *key])
            self._habits[key] = Habit(rng.random(len(MODES)), float(rng.random()),
                                      rng.random(self.num_classes + 1),
                                      float(rng.standard_normal()))
        return self._habits[key]

    def frame(self, frame: int, key: tuple[int, ...]) -> np.random.Generator:
        return np.random.default_rng([self.seed, 8, int(frame), *key])


class _FrameDraw:
    """One object's draws in one frame: each mode takes its habit with prob. persistence."""

    def __init__(self, habit: Habit, rng: np.random.Generator, persistence: float):
        own = rng.random(len(MODES)) < persistence  # fixed draw count: knobs don't shift it
        self.u = np.where(own, habit.u, rng.random(len(MODES)))
        fresh_pick, fresh_rank = rng.random(), rng.random(habit.bleed_rank.shape)
        self.pick = habit.pick if own[MODE["confusion"]] else fresh_pick
        self.bleed_rank = habit.bleed_rank if own[MODE["bleed"]] else fresh_rank
        w = np.sqrt(persistence)
        self.confidence = w * habit.confidence + np.sqrt(1 - persistence) * rng.standard_normal()
        self.noise = float(rng.standard_normal())
        self.rng = rng  # cut directions and jagged edges

    def fires(self, mode: str, q: float) -> bool:
        return bool(self.u[MODE[mode]] < q)


@dataclasses.dataclass
class FrameView:
    """What a detection's odds depend on besides the labels: distance and occlusion."""

    depth: np.ndarray | None = None  # float [H, W] metres, 0 = none
    footprint: dict[int, int] | None = None  # GT instance id -> unoccluded pixels in frame
    # persistent false positives seen in this frame: (mask bool [H, W], class id, anchor
    # index); None = the scene has no anchors (all false positives are per frame)
    hallucinations: list[tuple[np.ndarray, int, int]] | None = None


@dataclasses.dataclass
class _Region:
    mask: np.ndarray  # bool [H, W]
    cls: int
    is_thing: bool
    key: tuple[int, ...]
    ids: tuple[int, ...]  # GT instance ids in it (empty for stuff)


def _regions(sem: np.ndarray, inst: np.ndarray, thing: np.ndarray, min_px: int):
    """True regions of one frame: thing instances, then pieces of stuff (one key per class)."""
    out = []
    is_thing_px = thing[sem] & (inst > 0)
    keys = np.unique(inst[is_thing_px]) if is_thing_px.any() else np.zeros(0, np.int64)
    for key in keys:
        m = is_thing_px & (inst == key)
        out.append(_Region(m, int(np.bincount(sem[m]).argmax()), True, (THING, int(key)),
                           (int(key),)))
    rest = (sem > 0) & ~is_thing_px
    for cls in np.unique(sem[rest]):
        n, comp, stats, _ = cv2.connectedComponentsWithStats(
            (rest & (sem == cls)).astype(np.uint8), connectivity=8)
        for k in np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_px) + 1:
            out.append(_Region(comp == k, int(cls), bool(thing[cls]), (STUFF, int(cls)), ()))
    return out


def _touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _merge_touching(regions: list[_Region], params: dict, draws: DetectorDraws, frame: int):
    """Under-segmentation: touching same-class thing instances merge, per pair (sorted GT ids)."""
    things = [i for i, r in enumerate(regions) if r.key[0] == THING]
    if params["under_seg"] <= 0 or len(things) < 2:
        return regions
    kernel = np.ones((5, 5), np.uint8)
    grown = {i: cv2.dilate(regions[i].mask.astype(np.uint8), kernel).astype(bool) for i in things}
    root = list(range(len(regions)))

    def find(i):
        while root[i] != i:
            i = root[i]
        return i

    for ai, a in enumerate(things):
        for b in things[ai + 1:]:
            if regions[a].cls != regions[b].cls or not (grown[a] & regions[b].mask).any():
                continue
            key = (PAIR, *sorted((regions[a].ids[0], regions[b].ids[0])))
            draw = _FrameDraw(draws.habit(key), draws.frame(frame, key), params["persistence"])
            if draw.fires("under_seg", params["under_seg"]):
                ra, rb = find(a), find(b)
                root[max(ra, rb)] = min(ra, rb)
    out = []
    for i, r in enumerate(regions):
        if find(i) != i:
            continue
        group = [regions[j] for j in range(len(regions)) if find(j) == i]
        mask = np.logical_or.reduce([g.mask for g in group])
        out.append(_Region(mask, r.cls, r.is_thing, r.key, tuple(k for g in group for k in g.ids)))
    return out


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


def _bleed(mask: np.ndarray, sem: np.ndarray, cls: int, rank: np.ndarray) -> np.ndarray:
    """Grow a mask into the neighbouring region of one class: the highest-ranked around it."""
    h = mask.shape[0]
    r = int(np.clip(BLEED_FRAC * np.sqrt(mask.sum() / np.pi), 2, max(2, BLEED_MAX_FRAC * h)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    ring = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool) & ~mask
    around = np.unique(sem[ring])
    around = around[(around > 0) & (around != cls)]
    if around.size == 0:
        return mask
    target = around[np.argmax(rank[around])]
    return mask | (ring & (sem == target))


def _noisy_boundary(mask: np.ndarray, radius: int, jagged: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Erode (radius < 0) or dilate by |radius| px, then roughen the edge with a noise field."""
    h, w = mask.shape
    m = mask.astype(np.uint8)
    if radius != 0:
        size = 2 * abs(radius) + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        m = cv2.dilate(m, kernel) if radius > 0 else cv2.erode(m, kernel)
    if jagged > 0 and m.any():
        soft = cv2.GaussianBlur(m.astype(np.float32), (0, 0), max(1.0, 3.0 * h / BASE_ROWS))
        cell = max(4, h // 24)
        coarse = rng.standard_normal((h // cell + 2, w // cell + 2)).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        band = 4.0 * soft * (1.0 - soft)  # 1 on the edge, 0 far from it: no stray blobs
        return soft + jagged * band * field > 0.5
    return m.astype(bool)


def _radius(u: float, params: dict, h: int) -> int:
    """Signed erosion/dilation radius in px from a uniform u (0: most eroded, 1: most dilated)."""
    r_max = params["boundary_px"] * h / BASE_ROWS
    return int(round((2 * u - 1) * r_max))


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


def belief_score(confidence: float, noise: float, area: float, border: bool,
                 score_noise: float) -> float:
    """Detector confidence in [0.3, 0.95] from its belief alone (no GT quality, no class check).

    confidence: the object's standard-normal confidence; noise: a standard normal of this
    frame; area: share of the frame the detected object covers; border: it is cut by the border.
    """
    z = (SCORE_OBJECT * confidence + score_noise * noise
         + SCORE_SIZE * (np.log10(max(area, 1e-6)) + 2.0) - SCORE_BORDER * border)
    return float(0.3 + 0.65 / (1.0 + np.exp(-z)))


def thing_miss_rate(params: dict, area: float, border: bool, depth_m: float,
                    visible: float) -> float:
    """Miss probability of a thing: small, cut by the border, far (m), occluded (visible share)."""
    q = (params["miss_base"] + params["miss_small"] * np.exp(-area / SMALL_AREA)
         + params["miss_border"] * border
         + params["miss_far"] * min(1.0, depth_m / FAR_DEPTH_M)
         + params["miss_occluded"] * (1.0 - visible))
    return float(np.clip(q, 0.0, 1.0))


def _view_terms(region: _Region, view: FrameView) -> tuple[float, float]:
    """(median depth m, 0 without depth; visible share of the unoccluded footprint, 1 unknown)."""
    depth_m = 0.0
    if view.depth is not None:
        d = view.depth[region.mask]
        d = d[np.isfinite(d) & (d > 0)]
        depth_m = float(np.median(d)) if d.size else 0.0
    visible = 1.0
    if view.footprint is not None and region.ids:
        foot = sum(view.footprint.get(k, 0) for k in region.ids)
        if foot > 0:
            visible = min(1.0, float(region.mask.sum()) / foot)
    return depth_m, visible


def simulate_detections(sem: np.ndarray, inst: np.ndarray, registry: ClassRegistry,
                        params: dict, draws: DetectorDraws, frame: int,
                        view: FrameView | None = None) -> list[Detection]:
    """Noisy detections of one frame from true labels (module docstring); order shuffled.

    sem: int [H, W] true classes already in prompt ids (0 = void or unprompted);
    inst: int [H, W] true instance ids (0 = none), consistent across frames (they key the
    objects' habits); params: resolve_params's dict (with persistence); frame: its index.
    """
    sem = np.asarray(sem, np.int64)
    inst = np.asarray(inst, np.int64)
    view = view or FrameView()
    hw = sem.shape
    npx = sem.size
    p = params["persistence"]
    thing = registry.thing_mask()
    partners = similar_partners(registry)
    regions = _regions(sem, inst, thing, max(1, int(params["min_region"] * npx)))
    regions = _merge_touching(regions, params, draws, frame)
    dets = []
    for region in regions:
        draw = _FrameDraw(draws.habit(region.key), draws.frame(frame, region.key), p)
        area = region.mask.sum() / npx
        border = _touches_border(region.mask)
        if region.is_thing:
            q_miss = thing_miss_rate(params, area, border, *_view_terms(region, view))
        else:
            q_miss = params["stuff_miss"]
        if draw.fires("miss", q_miss):
            continue
        cls = region.cls
        label = cls
        if partners[cls].size and draw.fires("confusion", params["confusion"]):
            label = int(partners[cls][int(draw.pick * partners[cls].size)])
        mask = region.mask
        if region.is_thing and draw.fires("bleed", params["bleed"]):
            mask = _bleed(mask, sem, cls, draw.bleed_rank)
        over = region.is_thing and draw.fires("over_seg", params["over_seg"])
        pieces = _split(mask, draw.rng) if over else [mask]
        radius = _radius(draw.u[MODE["boundary"]], params, hw[0])
        for piece in pieces:
            noisy = _noisy_boundary(piece, radius, params["jagged"], draw.rng)
            if noisy.any():  # the score sees the emitted mask, never the true region
                score = belief_score(draw.confidence, draw.noise, noisy.sum() / npx,
                                     _touches_border(noisy), params["score_noise"])
                dets.append(Detection(noisy, label, score, registry.names[label - 1]))
    for mask, cls, k in view.hallucinations or ():
        draw = _FrameDraw(draws.habit((ANCHOR, k)), draws.frame(frame, (ANCHOR, k)), p)
        noisy = _noisy_boundary(mask, _radius(draw.u[MODE["boundary"]], params, hw[0]),
                                params["jagged"], draw.rng)
        if noisy.any():
            score = belief_score(draw.confidence, draw.noise, noisy.sum() / npx,
                                 _touches_border(noisy), params["score_noise"])
            dets.append(Detection(noisy, cls, score, registry.names[cls - 1]))
    rng = draws.frame(frame, (FRAME,))
    thing_ids = np.flatnonzero(thing)
    fresh = params["false_pos"] * (1.0 - p if view.hallucinations is not None else 1.0)
    for _ in range(rng.poisson(fresh) if thing_ids.size else 0):
        blob = _noisy_boundary(_blob(hw, rng), _radius(rng.random(), params, hw[0]),
                               params["jagged"], rng)
        cls = int(rng.choice(thing_ids))
        score = belief_score(rng.standard_normal(), rng.standard_normal(), blob.sum() / npx,
                             _touches_border(blob), params["score_noise"])
        if blob.any():
            dets.append(Detection(blob, cls, score, registry.names[cls - 1]))
    return [dets[k] for k in rng.permutation(len(dets))]


class MeshFootprints:
    """Unoccluded image footprint of each GT instance: its mesh parts' convex hulls, filled."""

    def __init__(self, mesh):
        vertices = np.asarray(mesh.vertices, np.float64)
        faces = np.asarray(mesh.faces, np.int64)
        inst = np.asarray(mesh.vertex_attributes["instance"], np.int64)
        n = len(vertices)
        graph = coo_matrix((np.ones(faces.size), (np.repeat(faces[:, 0], 3), faces.ravel())),
                           shape=(n, n))
        _, part = connected_components(graph, directed=False)
        keep = np.flatnonzero(inst > 0)
        order = keep[np.argsort(part[keep], kind="stable")]
        self.vertices, part = vertices[order], part[order]
        self.starts = np.flatnonzero(np.r_[True, part[1:] != part[:-1]]) if order.size else \
            np.zeros(0, np.int64)
        self.ends = np.r_[self.starts[1:], len(order)].astype(np.int64)
        self.part_instance = inst[order][self.starts]

    def __call__(self, K: np.ndarray, c2w: np.ndarray, hw: tuple[int, int],
                 ids: np.ndarray) -> dict[int, int]:
        """{instance id: pixels of its footprint inside the frame} for the given ids.

        K: [3, 3]; c2w: [4, 4] exact camera-to-world pose; hw: (H, W).
        """
        wanted = np.isin(self.part_instance, ids)
        if not wanted.any():
            return {}
        uv, z = camera.project(self.vertices, K, c2w)
        uv = np.clip(uv, -1e5, 1e5)
        front = z > NEAR_M
        canvases: dict[int, np.ndarray] = {}
        for a, b, k in zip(self.starts[wanted], self.ends[wanted], self.part_instance[wanted]):
            pts = uv[a:b][front[a:b]]
            if len(pts) < 3:
                continue
            hull = cv2.convexHull(np.round(pts * 16).astype(np.int32))
            canvas = canvases.setdefault(int(k), np.zeros(hw, np.uint8))
            cv2.fillConvexPoly(canvas, hull, 1, lineType=cv2.LINE_8, shift=4)
        return {k: int(c.sum()) for k, c in canvases.items()}


@dataclasses.dataclass(frozen=True)
class Anchors:
    """Persistent hallucinations: world points on stuff surfaces the detector reads as things."""

    points: np.ndarray  # float [A, 3] world metres
    classes: np.ndarray  # int [A] prompt thing class ids
    radius_m: np.ndarray  # float [A] disc radius

    @classmethod
    def place(cls, scene: Scene, thing_ids: np.ndarray, rate: float,
              rng: np.random.Generator) -> "Anchors | None":
        """Enough anchors for `rate` of them in view per frame on average (None: no GT mesh).

        Candidates are stuff vertices of the GT mesh; how often one is seen is measured on a
        sample of frames (exact poses and depth), and the count rounded stochastically.
        """
        mesh = scene.gt_mesh
        attrs = getattr(mesh, "vertex_attributes", {}) if mesh is not None else {}
        if "instance" not in attrs or "semantic" not in attrs or not thing_ids.size:
            return None
        stuff = np.flatnonzero((np.asarray(attrs["instance"]) == 0)
                               & (np.asarray(attrs["semantic"]) > 0))
        if not stuff.size:
            return None
        cand = np.asarray(mesh.vertices, np.float64)[
            rng.choice(stuff, min(ANCHOR_CANDIDATES, stuff.size), replace=False)]
        frames = np.unique(np.linspace(0, scene.num_frames - 1,
                                       min(ANCHOR_FRAMES, scene.num_frames)).round().astype(int))
        seen = np.mean([camera.visible(cand, scene.K[i], scene.eval_c2w[i], scene.eval_depth(i),
                                       tol=ANCHOR_TOL_M)[0].mean() for i in frames])
        x = rate / max(seen, 1e-3)
        n = min(len(cand), int(np.floor(x) + (rng.random() < x - np.floor(x))))
        pick = rng.choice(len(cand), n, replace=False)
        lo, hi = np.log(ANCHOR_RADIUS_M)
        return cls(cand[pick], rng.choice(thing_ids, n),
                   np.exp(rng.uniform(lo, hi, n)))

    def in_frame(self, K: np.ndarray, c2w: np.ndarray,
                 depth: np.ndarray) -> list[tuple[np.ndarray, int, int]]:
        """(disc mask bool [H, W], class, anchor index) of the anchors visible in a frame."""
        h, w = depth.shape
        seen, _ = camera.visible(self.points, K, c2w, depth, tol=ANCHOR_TOL_M)
        uv, z = camera.project(self.points, K, c2w)
        out = []
        for k in np.flatnonzero(seen):
            r = max(1, int(round(K[0, 0] * self.radius_m[k] / z[k])))
            m = np.zeros((h, w), np.uint8)
            cv2.circle(m, (int(round(uv[k, 0])), int(round(uv[k, 1]))), r, 1, -1)
            out.append((m.astype(bool), int(self.classes[k]), int(k)))
        return out


class SimulatedMasks:
    """Mask model over a synthetic scene's ground truth (see module docstring)."""

    def __init__(self, scene: Scene, config: ml_collections.ConfigDict):
        if not scene.has_labels:
            raise ValueError(f"perception.masks.backend='simulated' needs ground-truth labels, "
                             f"but scene {scene.name!r} has none; use 'precomputed' or 'onnx'")
        self.scene = scene
        self.registry = class_registry(config)
        self.params = resolve_params(config.perception.simulated)
        self.draws = DetectorDraws(int(config.seed), self.registry.num_classes)
        # GT ids -> prompt ids by class name (scene without its own registry: same ids)
        self.remap = (self.registry.remap_table(scene.classes) if scene.classes is not None
                      else np.arange(self.registry.num_classes + 1))
        mesh = scene.gt_mesh
        has_ids = mesh is not None and "instance" in getattr(mesh, "vertex_attributes", {})
        self.footprints = MeshFootprints(mesh) if has_ids else None
        self.anchors = Anchors.place(
            scene, np.flatnonzero(self.registry.thing_mask()),
            self.params["false_pos"] * self.params["persistence"],
            np.random.default_rng([self.draws.seed, 9]))

    def true_labels(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(semantic in prompt ids, instance) int64 [H, W] of frame `index`."""
        gt_sem = np.asarray(self.scene.semantic[index], np.int64)
        if gt_sem.size and gt_sem.max() >= len(self.remap):
            raise ValueError(f"scene {self.scene.name!r} frame {self.scene.names[index]!r}: "
                             f"semantic id {gt_sem.max()} outside its class registry")
        return self.remap[gt_sem], np.asarray(self.scene.instance[index], np.int64)

    def view(self, index: int, inst: np.ndarray) -> FrameView:
        """Depth, unoccluded footprints and anchored hallucinations of frame `index`."""
        footprint = None
        if self.footprints is not None:
            ids = np.unique(inst[inst > 0])
            footprint = self.footprints(self.scene.K[index], self.scene.eval_c2w[index],
                                        inst.shape, ids)
        hallucinations = None
        if self.anchors is not None:
            hallucinations = self.anchors.in_frame(self.scene.K[index],
                                                   self.scene.eval_c2w[index],
                                                   self.scene.eval_depth(index))
        return FrameView(np.asarray(self.scene.depth[index], np.float32), footprint,
                         hallucinations)

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> list[Detection]:
        sem, inst = self.true_labels(index)
        return simulate_detections(sem, inst, self.registry, self.params, self.draws,
                                   int(index), self.view(index, inst))
