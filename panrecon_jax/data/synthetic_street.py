"""The built-in outdoor street (KITTI-360 spirit): a ~100 m drive past parked cars and people.

World frame: metres, z up, x along the street (the driving direction), y to the left. The
road spans |y| <= 4.5, sidewalks (15 cm curbs) 4.5 <= |y| <= 7.5, then grass and building
blocks from |y| = 8.5. Stuff: road, sidewalk, building, vegetation (trees, hedges, grass).
Things: cars (parked on both sides, some close together; a few oncoming), poles, people
(some in touching pairs) and bicycles (some side by side in a rack). The camera drives the
right lane at about 1.6 m. The seed draws the street's character (`StreetStyle`: drive length
+-8%, building heights, widths and gaps, tree spacing, parking density, how many oncoming
cars, poles, people and bikes), then the layout and materials (`materials.py`). Depth is
dense or sparse like a projected 64-ring LiDAR; depth beyond `MAX_DEPTH_M` is 0 (no return)
while colour and labels are kept. Off-path views (sidewalks, the other lane) are attached as
`Scene.offpath`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from panrecon_jax.data import materials as mat
from panrecon_jax.data import primitives as prim
from panrecon_jax.data import raycast
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.layout import Builder, Look
from panrecon_jax.data.scene import Scene

# The generator's own class list: same names and order as configs/synthetic_street.py.
STREET_CLASSES = (
    "road|road|stuff|128,64,128",
    "sidewalk|sidewalk|stuff|244,35,232",
    "building|building|stuff|70,70,70",
    "vegetation|vegetation. tree|stuff|107,142,35",
    "car|car|thing|0,0,142",
    "pole|pole|thing|153,153,153",
    "person|person. pedestrian|thing|220,20,60",
    "bicycle|bicycle. bike|thing|119,11,32",
)
CAMERA_HEIGHT = 1.6
LANE_Y = -1.8  # the camera drives the right lane
MAX_DEPTH_M = 80.0
BASE_EDGE_M = 2.0  # GT mesh edge length before `mesh_subdivisions` halvings
CAMERA_CLEARANCE_M = 0.5
# Velodyne HDL-64E elevations: upper block +2 .. -8.33 deg, lower block -8.83 .. -24.33 deg.
LIDAR_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32),
                                       np.linspace(-8.83, -24.33, 32)])
# Beam spacing in azimuth: at 320 x 240 and 80 deg it leaves ~7% of pixels with depth, about
# the density of projected scans in KITTI-360's 1408 x 376 images.
LIDAR_AZIMUTH_STEP_DEG = 0.8
DEPTH_MODES = ("dense", "lidar")


class _Footprints:
    """Occupied discs on the ground (x, y, radius), to place objects without overlaps."""

    def __init__(self):
        self.discs = np.zeros((0, 3))

    def free(self, xy, r: float) -> bool:
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        d = np.linalg.norm(xy[:, None, :] - self.discs[None, :, :2], axis=-1)
        return bool((d >= r + self.discs[None, :, 2]).all())

    def take(self, xy, r: float) -> None:
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        self.discs = np.concatenate([self.discs, np.c_[xy, np.full(len(xy), r)]])

    def find(self, rng, sample, r: float, tries: int = 40):
        """The first of `tries` sampled positions (arrays [k, 2]) that is free, else None."""
        for _ in range(tries):
            xy = sample()
            if self.free(xy, r):
                self.take(xy, r)
                return xy
        return None


def _row(x: float, y: float, n: int, spacing: float) -> np.ndarray:
    """[n, 2] ground positions in a row along +x from (x, y)."""
    return np.stack([x + spacing * np.arange(n), np.full(n, y)], 1)


def _car(b: Builder, pose, paint: Look, glass: Look, tyre: Look):
    lab = b.new_object("car")
    length, width = 2.2 * b.rng.uniform(0.9, 1.1), 0.9 * b.rng.uniform(0.93, 1.05)
    b.add(prim.BOX, (0, 0, 0.57), (width, length, 0.35), paint, lab, pose=pose)
    b.add(prim.BOX, (0, -0.2, 1.2), (width - 0.08, 0.55 * length, 0.28), glass, lab, pose=pose)
    axle = prim.axes_matrix((0, 1, 0), (0, 0, 1))  # local z along the car's width
    for sy in (-0.65 * length, 0.65 * length):
        for sx in (-width + 0.1, width - 0.1):
            b.add(prim.CYLINDER, (sx, sy, 0.33), (0.33, 0.33, 0.11), tyre, lab, pose=pose, R=axle)


def _pole(b: Builder, pose, metal: Look, height: float):
    lab = b.new_object("pole")
    b.add(prim.CYLINDER, (0, 0, 0.15 + height / 2), (0.08, 0.08, height / 2), metal, lab, pose=pose)
    b.add(prim.BOX, (0, 0.5, 0.15 + height - 0.08), (0.12, 0.5, 0.08), metal, lab, pose=pose)


def _person(b: Builder, pose, clothes: Look, skin: Look, height: float):
    lab = b.new_object("person")
    z = 0.15
    legs = 0.48 * height
    torso = 0.34 * height
    head = 0.065 * height
    b.add(prim.BOX, (0, 0, z + legs / 2), (0.17, 0.1, legs / 2), clothes, lab, pose=pose)
    b.add(prim.CYLINDER, (0, 0, z + legs + torso / 2), (0.2, 0.2, torso / 2), clothes, lab,
          pose=pose)
    b.add(prim.SPHERE, (0, 0, z + height - head), (head, head, head), skin, lab, pose=pose)


def _bicycle(b: Builder, pose, frame: Look, tyre: Look):
    lab = b.new_object("bicycle")
    z = 0.15
    axle = prim.axes_matrix((0, 1, 0), (0, 0, 1))  # wheels spin about the bike's local x
    for sy in (-0.52, 0.52):
        b.add(prim.CYLINDER, (0, sy, z + 0.34), (0.34, 0.34, 0.02), tyre, lab, pose=pose, R=axle)
    b.add(prim.BOX, (0, 0, z + 0.62), (0.02, 0.42, 0.025), frame, lab, pose=pose)
    b.add(prim.BOX, (0, -0.18, z + 0.46), (0.02, 0.025, 0.16), frame, lab, pose=pose)
    b.add(prim.BOX, (0, 0.45, z + 0.85), (0.28, 0.02, 0.02), frame, lab, pose=pose)
    b.add(prim.BOX, (0, -0.18, z + 0.66), (0.07, 0.11, 0.02), tyre, lab, pose=pose)


def _tree(b: Builder, x: float, y: float, crown: float, bark: Look, leaves: Look):
    lab = b.new_object("vegetation")
    trunk_h = b.rng.uniform(2.6, 3.4)  # crown bottom >= 2 m, above everyone's head
    b.add(prim.CYLINDER, (x, y, 0.15 + trunk_h / 2), (0.18, 0.18, trunk_h / 2), bark, lab)
    b.add(prim.SPHERE, (x, y, 0.15 + trunk_h + 0.5 * crown), (crown,) * 3, leaves, lab)


@dataclasses.dataclass(frozen=True)
class StreetStyle:
    """What one seed's street is like: its buildings, greenery, traffic and people."""

    length: float  # metres driven
    lane_y: float
    eye_height: float
    building_height: tuple[float, float]
    building_width: tuple[float, float]
    building_gap: float  # probability of a gap (hedge, grass) before a building
    tree_spacing: float
    tree_presence: float
    bumper_to_bumper: float  # probability that a parked car stands right behind the last
    parking_gap: tuple[float, float]
    oncoming: int
    pole_spacing: float
    people: int
    pairs: float  # probability that a person walks in a touching pair
    rack: int  # look-alike bikes side by side in the rack
    lone_bikes: int


def street_style(rng: np.random.Generator, length: float) -> StreetStyle:
    """Draw the street's character from the seed (the drive is `length` +- 8%)."""
    low = float(rng.uniform(4.0, 8.0))
    narrow = float(rng.uniform(6.0, 10.0))
    return StreetStyle(
        length=length * float(rng.uniform(0.92, 1.08)),
        lane_y=LANE_Y + float(rng.uniform(-0.2, 0.2)),
        eye_height=CAMERA_HEIGHT + float(rng.uniform(-0.08, 0.08)),
        building_height=(low, low + float(rng.uniform(6.0, 18.0))),
        building_width=(narrow, narrow + float(rng.uniform(4.0, 10.0))),
        building_gap=float(rng.uniform(0.1, 0.45)),
        tree_spacing=float(rng.uniform(16.0, 36.0)), tree_presence=float(rng.uniform(0.6, 1.0)),
        bumper_to_bumper=float(rng.uniform(0.25, 0.6)),
        parking_gap=(float(rng.uniform(5.0, 9.0)), float(rng.uniform(14.0, 28.0))),
        oncoming=int(rng.integers(1, 5)), pole_spacing=float(rng.uniform(18.0, 34.0)),
        people=int(rng.integers(4, 11)), pairs=float(rng.uniform(0.25, 0.5)),
        rack=int(rng.integers(2, 5)),
        lone_bikes=int(rng.integers(0, 4)))


def street_parts(classes: ClassRegistry, rng: np.random.Generator,
                 style: StreetStyle) -> list[prim.Part]:
    """All parts of the street for a drive of `style.length` metres along +x."""
    b = Builder(classes, rng)
    length = style.length
    x0, x1 = -25.0, length + MAX_DEPTH_M + 10.0
    xc, xh = (x0 + x1) / 2, (x1 - x0) / 2
    # ---- stuff ----
    road = b.new_object("road")
    b.add(prim.QUAD, (xc, 0, 0), (xh, 4.5, 0), mat.for_class(rng, "road"), road)
    b.add(prim.QUAD, (xc, 0, 0.002), (xh, 0.08, 0),
          b.look(prim.STRIPES, (0.92, 0.92, 0.9), (0.33, 0.33, 0.35), 3.0, jitter=0.01), road)
    walk = b.new_object("sidewalk")
    paving = mat.for_class(rng, "sidewalk")
    for side in (-1, 1):
        b.add(prim.BOX, (xc, side * 6.0, 0.075), (xh, 1.5, 0.075), paving, walk)
    veg = b.new_object("vegetation")
    grass = mat.for_class(rng, "grass")
    for side in (-1, 1):
        b.add(prim.QUAD, (xc, side * 13.75, 0.0), (xh, 6.25, 0), grass, veg)
    building = b.new_object("building")
    for side in (-1, 1):
        x = x0
        while x < x1:
            width = rng.uniform(*style.building_width)
            if rng.random() < style.building_gap:  # a gap with a hedge and grass behind
                gap = rng.uniform(4.0, 8.0)
                b.add(prim.BOX, (x + gap / 2, side * 9.0, 0.6), (gap / 2 - 0.3, 0.4, 0.6),
                      mat.for_class(rng, "hedge"), veg)
                x += gap
            depth, height = rng.uniform(8.0, 14.0), rng.uniform(*style.building_height)
            setback = rng.uniform(0.0, 2.0)
            b.add(prim.BOX, (x + width / 2, side * (8.5 + setback + depth / 2), height / 2),
                  (width / 2 - 0.05, depth / 2, height / 2), mat.for_class(rng, "building"),
                  building)
            x += width
    bark, leaves = mat.for_class(rng, "bark"), mat.for_class(rng, "tree")
    ground = _Footprints()  # sidewalk objects: trees (their crowns), poles, people, bikes
    for side in (-1, 1):
        for x in np.arange(x0 + 8, x1 - 5, style.tree_spacing) + rng.uniform(-4, 4):
            crown = float(rng.uniform(0.9, 1.5))
            x = float(x + rng.uniform(-1.5, 1.5))
            if rng.random() < style.tree_presence:
                ground.take((x, side * 6.9), crown)
                _tree(b, x, side * 6.9, crown, mat.variant(rng, bark), mat.variant(rng, leaves))
    # ---- things ----
    tyre = mat.for_class(rng, "tyre")
    glass = mat.for_class(rng, "window")
    for side in (-1, 1):  # parked cars, often bumper to bumper
        x = rng.uniform(-15, -5)
        while x < length + 30:
            yaw = np.pi / 2 if side > 0 else -np.pi / 2
            _car(b, (x, side * 3.55, yaw + rng.uniform(-0.03, 0.03)), mat.for_class(rng, "car"),
                 glass, tyre)
            x += 4.9 + (rng.uniform(0.2, 0.8) if rng.random() < style.bumper_to_bumper
                        else rng.uniform(*style.parking_gap))
    n = style.oncoming
    for x in np.linspace(25, length + 30, n) + rng.uniform(-5, 5, n):  # oncoming lane
        _car(b, (float(x), 1.6, np.pi / 2 + rng.uniform(-0.04, 0.04)), mat.for_class(rng, "car"),
             glass, tyre)
    metal = mat.for_class(rng, "pole")
    for side in (-1, 1):
        start = -10.0 + rng.uniform(0, style.pole_spacing)
        for x in np.arange(start, length + 30, style.pole_spacing):
            x = float(x + rng.uniform(-1, 1))
            ground.take((x, side * 4.85), 0.15)
            _pole(b, (x, side * 4.85, np.pi if side > 0 else 0.0), mat.variant(rng, metal),
                  float(rng.uniform(5.5, 8.5)))
    skin_tones = [mat.for_class(rng, "skin") for _ in range(3)]
    for k, x in enumerate(np.linspace(12, length + 20, style.people)):
        side = 1 if k % 2 else -1
        n = 2 if k == 0 or rng.random() < style.pairs else 1  # some walk in touching pairs
        spot = ground.find(rng, lambda: _row(x + rng.uniform(-5, 5), side * rng.uniform(5.3, 7.2),
                                             n, 0.41), 0.2)
        if spot is None:
            continue
        for xy in spot:
            _person(b, (xy[0], xy[1], rng.uniform(-np.pi, np.pi)), mat.for_class(rng, "person"),
                    mat.variant(rng, skin_tones[int(rng.integers(3))]),
                    float(rng.uniform(1.6, 1.85)))
    # look-alike bikes side by side in a rack, facing the road
    frame = mat.for_class(rng, "bicycle")
    rack = (ground.find(rng, lambda: _row(0.45 * length + rng.uniform(-15, 15), -6.6, style.rack,
                                          0.6), 0.9))
    for xy in [] if rack is None else rack:
        _bicycle(b, (xy[0], xy[1], 0.0), mat.variant(rng, frame, hue=0.005, value=0.02), tyre)
    for x in np.linspace(0.15, 0.85, style.lone_bikes) * length:
        side = rng.choice([-1, 1])
        spot = ground.find(rng, lambda: np.array([[x + rng.uniform(-8, 8), side * 6.5]]), 0.9)
        if spot is not None:
            _bicycle(b, (spot[0, 0], spot[0, 1], np.pi / 2 + rng.uniform(-0.3, 0.3)),
                     mat.for_class(rng, "bicycle"), tyre)
    return b.parts


def _poses(eye: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch),
                    np.broadcast_to(np.sin(pitch), yaw.shape)], 1)
    return np.stack([raycast.look_at(e, e + f) for e, f in zip(eye, fwd)])


def street_trajectory(num_frames: int, style: StreetStyle,
                      rng: np.random.Generator) -> np.ndarray:
    """c2w float64 [N, 4, 4]: driving +x in the right lane at eye height, small wander, sway."""
    t = np.linspace(0.0, 1.0, num_frames)
    phase = rng.uniform(0, 2 * np.pi, 3)
    x = style.length * t
    y = style.lane_y + 0.15 * np.sin(2 * np.pi * 1.5 * t + phase[0])
    z = style.eye_height + 0.02 * np.sin(2 * np.pi * 9 * t + phase[1])
    yaw = 0.05 * np.sin(2 * np.pi * 2 * t + phase[2])
    return _poses(np.stack([x, y, z], 1), yaw, np.full_like(yaw, -0.03))


def offpath_poses(count: int, style: StreetStyle, parts: prim.PartSet,
                  rng: np.random.Generator) -> np.ndarray:
    """c2w float64 [count, 4, 4]: from the sidewalks (1.2-1.9 m) and the other lane, driving back.

    Even views stand on a sidewalk looking along it or across the road; odd views drive the
    oncoming lane facing -x; all keep `CAMERA_CLEARANCE_M` from every part.
    """
    poses = []
    for k in range(count):
        for _ in range(500):
            x = rng.uniform(0.05, 0.95) * style.length
            if k % 2 == 0:
                side = rng.choice([-1.0, 1.0])
                eye = np.array([x, side * rng.uniform(5.2, 7.4), 0.15 + rng.uniform(1.2, 1.9)])
                yaw = rng.choice([0.0, np.pi, -side * np.pi / 2]) + rng.uniform(-0.5, 0.5)
            else:
                eye = np.array([x, -LANE_Y + rng.uniform(-0.3, 0.3), rng.uniform(1.2, 2.0)])
                yaw = np.pi + rng.uniform(-0.15, 0.15)
            if not parts.inside_aabbs(eye[None], margin=CAMERA_CLEARANCE_M)[0]:
                break
        else:
            raise ValueError(f"street generator: no free place for off-path view {k}")
        poses.append(_poses(eye[None], np.array([yaw]), np.array([rng.uniform(-0.12, 0.02)]))[0])
    return np.stack(poses)


def make_street(synthetic_cfg, *, seed: int) -> Scene:
    """The street Scene with rgb, depth (dense or LiDAR-like), GT labels and mesh, from `seed`.

    `synthetic_cfg` is config.data.synthetic (num_frames, height, width, fov_deg,
    street_length_m, street_depth "dense" | "lidar", mesh_subdivisions, offpath_frames); the
    seed draws the street's character (`street_style`), its layout and an off-path view set.
    """
    n, h, w = int(synthetic_cfg.num_frames), int(synthetic_cfg.height), int(synthetic_cfg.width)
    length = float(synthetic_cfg.street_length_m)
    mode = str(synthetic_cfg.street_depth)
    if n < 1 or h < 2 or w < 2:
        raise ValueError(f"data.synthetic: num_frames >= 1 and height, width >= 2 needed, "
                         f"got {n}, {h}, {w}")
    if mode not in DEPTH_MODES:
        raise ValueError(f"data.synthetic.street_depth must be one of {DEPTH_MODES}, got {mode!r}")
    if not 5.0 <= length <= 2000.0:
        raise ValueError(f"data.synthetic.street_length_m must be in [5, 2000] m, got {length}")
    subdiv = int(synthetic_cfg.mesh_subdivisions)
    if subdiv < 0:
        raise ValueError(f"data.synthetic.mesh_subdivisions must be >= 0, got {subdiv}")
    n_off = int(synthetic_cfg.offpath_frames)
    if n_off < 0:
        raise ValueError(f"data.synthetic.offpath_frames must be >= 0, got {n_off}")
    rng = np.random.default_rng(seed)
    classes = ClassRegistry.from_specs(STREET_CLASSES)
    style = street_style(rng, length)
    parts = prim.PartSet.pack(street_parts(classes, rng, style))
    c2w = street_trajectory(n, style, rng)
    K = raycast.intrinsics_from_fov(h, w, float(synthetic_cfg.fov_deg))
    mesh = prim.labelled_mesh(parts, max_edge=BASE_EDGE_M / 2 ** subdiv)
    c2w_off = offpath_poses(n_off, style, parts, rng) if n_off else None
    return raycast.generated_scene(
        parts, K, c2w, c2w_off, lambda p, k, c: _render(p, k, c, h, w, mode),
        clearance_m=CAMERA_CLEARANCE_M, generator="street", seed=seed, classes=classes,
        gt_mesh=mesh, outdoor=True, source=f"synthetic_street(seed={seed}, depth={mode})")


def _render(parts: prim.PartSet, K, c2w: np.ndarray, h: int, w: int, mode: str) -> dict:
    """Rendered frames; in "lidar" mode only the pixels of LiDAR beams keep their depth."""
    frames = raycast.render_frames(parts, K, c2w, h, w, max_depth=MAX_DEPTH_M)
    if mode == "lidar":
        for i in range(len(c2w)):
            keep = raycast.lidar_mask(K, c2w[i], h, w, elevations_deg=LIDAR_ELEVATIONS_DEG,
                                      azimuth_step_deg=LIDAR_AZIMUTH_STEP_DEG)
            frames["depth"][i][~keep] = 0.0
    return frames
