"""The built-in outdoor street (KITTI-360 spirit): a ~100 m drive past parked cars and people.

World frame: metres, z up, x along the street (the driving direction), y to the left. The
road spans |y| <= 4.5, sidewalks (15 cm curbs) 4.5 <= |y| <= 7.5, then grass and building
blocks from |y| = 8.5. Stuff: road, sidewalk, building, vegetation (trees, hedges, grass).
Things: cars (parked on both sides, some close together; a few oncoming), poles, people
(some in touching pairs) and bicycles (some side by side in a rack). The camera drives the
right lane at 1.6 m. Depth is dense or sparse like a projected 64-ring LiDAR; depth beyond
`MAX_DEPTH_M` is 0 (no return) while colour and labels are kept.
"""

from __future__ import annotations

import numpy as np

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


def street_parts(classes: ClassRegistry, rng: np.random.Generator,
                 length: float) -> list[prim.Part]:
    """All parts of the street for a drive of `length` metres along +x."""
    b = Builder(classes, rng)
    x0, x1 = -25.0, length + MAX_DEPTH_M + 10.0
    xc, xh = (x0 + x1) / 2, (x1 - x0) / 2
    # ---- stuff ----
    road = b.new_object("road")
    b.add(prim.QUAD, (xc, 0, 0), (xh, 4.5, 0), b.look(prim.NOISE, (0.3, 0.3, 0.32),
                                                      (0.42, 0.42, 0.44), 0.4, jitter=0.02), road)
    b.add(prim.QUAD, (xc, 0, 0.002), (xh, 0.08, 0),
          b.look(prim.STRIPES, (0.92, 0.92, 0.9), (0.33, 0.33, 0.35), 3.0, jitter=0.01), road)
    walk = b.new_object("sidewalk")
    paving = b.look(prim.CHECKER, (0.68, 0.66, 0.62), (0.58, 0.56, 0.53), 0.6)
    for side in (-1, 1):
        b.add(prim.BOX, (xc, side * 6.0, 0.075), (xh, 1.5, 0.075), paving, walk)
    veg = b.new_object("vegetation")
    grass = b.look(prim.NOISE, (0.25, 0.45, 0.15), (0.38, 0.58, 0.22), 0.8)
    for side in (-1, 1):
        b.add(prim.QUAD, (xc, side * 13.75, 0.0), (xh, 6.25, 0), grass, veg)
    building = b.new_object("building")
    for side in (-1, 1):
        x = x0
        while x < x1:
            width = rng.uniform(8.0, 18.0)
            if rng.random() < 0.3:  # a gap with a hedge and grass behind
                gap = rng.uniform(4.0, 8.0)
                b.add(prim.BOX, (x + gap / 2, side * 9.0, 0.6), (gap / 2 - 0.3, 0.4, 0.6),
                      b.look(prim.NOISE, (0.15, 0.35, 0.12), (0.25, 0.5, 0.18), 0.15), veg)
                x += gap
            depth, height = rng.uniform(8.0, 14.0), rng.uniform(6.0, 22.0)
            setback = rng.uniform(0.0, 2.0)
            facade = b.look(int(rng.choice([prim.CHECKER, prim.STRIPES, prim.NOISE])),
                            rng.uniform(0.45, 0.9, 3), rng.uniform(0.15, 0.45, 3),
                            float(rng.uniform(0.8, 2.0)))
            b.add(prim.BOX, (x + width / 2, side * (8.5 + setback + depth / 2), height / 2),
                  (width / 2 - 0.05, depth / 2, height / 2), facade, building)
            x += width
    bark = b.look(prim.STRIPES, (0.35, 0.25, 0.17), (0.28, 0.2, 0.13), 0.1)
    leaves = b.look(prim.NOISE, (0.12, 0.38, 0.1), (0.3, 0.6, 0.2), 0.35)
    ground = _Footprints()  # sidewalk objects: trees (their crowns), poles, people, bikes
    for side in (-1, 1):
        for x in np.arange(x0 + 8, x1 - 5, 28.0) + rng.uniform(-4, 4):
            crown = float(rng.uniform(1.0, 1.4))
            x = float(x + rng.uniform(-1.5, 1.5))
            ground.take((x, side * 6.9), crown)
            _tree(b, x, side * 6.9, crown, bark, leaves)
    # ---- things ----
    tyre = b.look(prim.SOLID, (0.08, 0.08, 0.08), (0.08, 0.08, 0.08), 1.0, jitter=0.01)
    glass = b.look(prim.STRIPES, (0.2, 0.25, 0.3), (0.1, 0.12, 0.15), 0.25)
    for side in (-1, 1):  # parked cars, often bumper to bumper
        x = rng.uniform(-15, -5)
        while x < length + 30:
            yaw = np.pi / 2 if side > 0 else -np.pi / 2
            paint = b.look(int(rng.choice([prim.SOLID, prim.NOISE])), rng.uniform(0.1, 0.9, 3),
                           rng.uniform(0.1, 0.9, 3), 0.3)
            _car(b, (x, side * 3.55, yaw + rng.uniform(-0.03, 0.03)), paint, glass, tyre)
            x += 4.9 + (rng.uniform(0.2, 0.8) if rng.random() < 0.45 else rng.uniform(8, 22))
    for x in np.linspace(25, length + 30, 3) + rng.uniform(-5, 5, 3):  # oncoming lane
        paint = b.look(prim.SOLID, rng.uniform(0.1, 0.9, 3), (0, 0, 0), 1.0)
        _car(b, (float(x), 1.6, np.pi / 2 + rng.uniform(-0.04, 0.04)), paint, glass, tyre)
    metal = b.look(prim.SOLID, (0.45, 0.46, 0.48), (0.45, 0.46, 0.48), 1.0)
    for side in (-1, 1):
        for x in np.arange(-10.0 + (9 if side > 0 else 0), length + 30, 26.0):
            x = float(x + rng.uniform(-1, 1))
            ground.take((x, side * 4.85), 0.15)
            _pole(b, (x, side * 4.85, np.pi if side > 0 else 0.0), metal,
                  float(rng.uniform(6.0, 8.0)))
    skin = b.look(prim.SOLID, (0.85, 0.65, 0.5), (0.85, 0.65, 0.5), 1.0)
    for k, x in enumerate(np.linspace(12, length + 20, 7)):
        side = 1 if k % 2 else -1
        n = 2 if k % 3 == 0 else 1  # some people walk in touching pairs
        spot = ground.find(rng, lambda: _row(x + rng.uniform(-5, 5), side * rng.uniform(5.3, 7.2),
                                             n, 0.41), 0.2)
        if spot is None:
            continue
        for xy in spot:
            clothes = b.look(int(rng.choice([prim.STRIPES, prim.CHECKER, prim.NOISE])),
                             rng.uniform(0.1, 0.9, 3), rng.uniform(0.1, 0.9, 3), 0.08)
            _person(b, (xy[0], xy[1], rng.uniform(-np.pi, np.pi)), clothes, skin,
                    float(rng.uniform(1.6, 1.85)))
    frame = b.look(prim.SOLID, (0.7, 0.1, 0.1), (0.7, 0.1, 0.1), 1.0)
    # three look-alike bikes side by side in a rack, facing the road
    rack = ground.find(rng, lambda: _row(0.45 * length + rng.uniform(-15, 15), -6.6, 3, 0.6), 0.9)
    for xy in [] if rack is None else rack:
        _bicycle(b, (xy[0], xy[1], 0.0), frame, tyre)
    for x in (0.2 * length, 0.8 * length):
        spot = ground.find(rng, lambda: np.array([[x + rng.uniform(-8, 8), 6.5]]), 0.9)
        if spot is not None:
            _bicycle(b, (spot[0, 0], spot[0, 1], np.pi / 2 + rng.uniform(-0.3, 0.3)),
                     b.look(prim.SOLID, rng.uniform(0.1, 0.9, 3), (0, 0, 0), 1.0), tyre)
    return b.parts


def street_trajectory(num_frames: int, length: float, rng: np.random.Generator) -> np.ndarray:
    """c2w float64 [N, 4, 4]: driving +x in the right lane at 1.6 m, small wander and sway."""
    t = np.linspace(0.0, 1.0, num_frames)
    phase = rng.uniform(0, 2 * np.pi, 3)
    x = length * t
    y = LANE_Y + 0.15 * np.sin(2 * np.pi * 1.5 * t + phase[0])
    z = CAMERA_HEIGHT + 0.02 * np.sin(2 * np.pi * 9 * t + phase[1])
    yaw = 0.05 * np.sin(2 * np.pi * 2 * t + phase[2])
    pitch = -0.03
    eye = np.stack([x, y, z], 1)
    fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch),
                    np.full_like(yaw, np.sin(pitch))], 1)
    return np.stack([raycast.look_at(e, e + f) for e, f in zip(eye, fwd)])


def make_street(synthetic_cfg, *, seed: int) -> Scene:
    """The street Scene with rgb, depth (dense or LiDAR-like), GT labels and mesh, from `seed`.

    `synthetic_cfg` is config.data.synthetic (num_frames, height, width, fov_deg,
    street_length_m, street_depth "dense" | "lidar", mesh_subdivisions).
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
    rng = np.random.default_rng(seed)
    classes = ClassRegistry.from_specs(STREET_CLASSES)
    parts = prim.PartSet.pack(street_parts(classes, rng, length))
    c2w = street_trajectory(n, length, rng)
    bad = np.flatnonzero(parts.inside_aabbs(c2w[:, :3, 3], margin=CAMERA_CLEARANCE_M))
    if bad.size:
        raise ValueError(f"street generator (seed {seed}): cameras {bad[:10].tolist()} are "
                         f"within {CAMERA_CLEARANCE_M} m of an object")
    K = raycast.intrinsics_from_fov(h, w, float(synthetic_cfg.fov_deg))
    frames = raycast.render_frames(parts, K, c2w, h, w, max_depth=MAX_DEPTH_M)
    if mode == "lidar":
        for i in range(n):
            keep = raycast.lidar_mask(K, c2w[i], h, w, elevations_deg=LIDAR_ELEVATIONS_DEG,
                                      azimuth_step_deg=LIDAR_AZIMUTH_STEP_DEG)
            frames["depth"][i][~keep] = 0.0
    mesh = prim.labelled_mesh(parts, max_edge=BASE_EDGE_M / 2 ** subdiv)
    return Scene(rgb=frames["rgb"], depth=frames["depth"], K=K, c2w=c2w,
                 names=[f"frame-{i:06d}" for i in range(n)], classes=classes,
                 semantic=frames["semantic"], instance=frames["instance"], gt_mesh=mesh,
                 name="synthetic_street", outdoor=True,
                 source=f"synthetic_street(seed={seed}, depth={mode})")
