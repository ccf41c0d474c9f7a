"""The built-in indoor room: a layout drawn from the seed, a two-loop camera path, ground truth.

World frame: metres, z up, the room spans [0, X] x [0, Y] x [0, Z] with X, Y, Z drawn from
the seed (`ROOM_RANGES`). The seed also draws the camera loop (centre, size, shape, start,
direction, height) and then which furniture groups are present, how many instances each
has, their materials (`materials.py`) and where they stand: each group is placed against a
wall or free on the floor, where it overlaps no other group and keeps the cameras
`CAMERA_CLEARANCE_M` away (in 3D: low furniture may stand under the camera path). Most
seeds keep the hard cases: touching look-alikes (cabinets side by side, stacked boxes), a
box hidden under a table, thin legs and lamp poles, an armchair (a sofa) that looks like a
chair. Objects are built in their own frame (x right, y = the way the object faces, z up).
Instance ids are 1..N in creation order, stuff (wall, floor, ceiling) has instance 0.
Off-path views (other heights and headings, places the loop does not pass) are attached
as `Scene.offpath`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from panrecon_jax.data import materials as mat
from panrecon_jax.data import primitives as prim
from panrecon_jax.data import raycast
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.layout import Builder, Look, compose
from panrecon_jax.data.scene import Scene

# The room's class list (configs/base.py imports it): name | prompt words | thing/stuff | colour.
ROOM_CLASSES = (
    "wall|wall|stuff|174,199,232",
    "floor|floor|stuff|152,223,138",
    "ceiling|ceiling|stuff|78,71,183",
    "chair|chair|thing|188,189,34",
    "table|table|thing|255,152,150",
    "sofa|sofa. couch|thing|140,86,75",
    "cabinet|cabinet|thing|31,119,180",
    "bed|bed|thing|255,187,120",
    "lamp|lamp|thing|219,219,141",
    "plant|plant|thing|44,160,44",
    "box|box|thing|172,114,82",
)
ROOM_RANGES = ((4.5, 7.0), (4.0, 6.0), (2.5, 3.0))  # metres, room x y z drawn in these
EYE_HEIGHT_RANGE = (1.37, 1.63)  # loop height; a 7 cm bob keeps eyes in 1.3 .. 1.7 m
OFFPATH_HEIGHTS = (1.0, 1.9)  # off-path views alternate these eye heights
CAMERA_CLEARANCE_M = 0.25  # no camera within this of any part's bounding box
PLACE_MARGIN_M = 0.05  # extra margin on the clearance when placing against the sampled path
GROUP_GAP_M = 0.03  # least gap between the bounding boxes of two groups
PATH_SAMPLES = 2000  # path samples the placement checks (spacing ~1 cm < PLACE_MARGIN_M)
BASE_EDGE_M = 0.2  # GT mesh edge length before `mesh_subdivisions` halvings


# ---- the camera path ------------------------------------------------------------------------
def _ramp(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@dataclasses.dataclass(frozen=True)
class RoomPath:
    """Two loops of a super-ellipse: looking in at the middle, out at the walls, in again."""

    center: tuple[float, float]
    half: tuple[float, float]  # outer half extents, metres
    inset: float  # the looking-out stretch runs this much further in
    power: float  # super-ellipse exponent (2 = ellipse, larger = rounded rectangle)
    theta0: float
    direction: float  # +1 counter-clockwise, -1 clockwise
    height: float
    t_out: tuple[float, float]  # path-time window of looking out
    wobble: tuple[float, float, float]  # phases of the yaw, pitch and height oscillations

    def at(self, t: np.ndarray):
        """(eye float64 [M, 3], yaw [M], pitch [M]) at path times t [M] in [0, 1]."""
        theta = self.theta0 + self.direction * 4 * np.pi * t
        s = _ramp((t - self.t_out[0]) / 0.1) - _ramp((t - self.t_out[1]) / 0.1)
        e = 2.0 / self.power
        c, n = np.cos(theta), np.sin(theta)
        ax, ay = self.half[0] - self.inset * s, self.half[1] - self.inset * s
        eye = np.stack([self.center[0] + ax * np.sign(c) * np.abs(c) ** e,
                        self.center[1] + ay * np.sign(n) * np.abs(n) ** e,
                        self.height + 0.07 * np.sin(2 * np.pi * 3 * t + self.wobble[2])], 1)
        # looking in, the view swings slowly to either side of the middle group, so the
        # far walls are seen past it
        yaw = (theta + np.pi * (1 - s) + 0.3 * np.sin(2 * np.pi * 7 * t + self.wobble[0])
               + 0.45 * (1 - s) * np.sin(2 * np.pi * 2.5 * t + self.wobble[1]))
        # looking in: now and then up at the far wall; looking out: down at the furniture
        pitch = -(0.3 * (1 - s) + 0.48 * s) + 0.13 * np.sin(2 * np.pi * 5 * t + self.wobble[1])
        return eye, yaw, pitch


def _poses(eye: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1)
    return np.stack([raycast.look_at(e, e + f) for e, f in zip(eye, fwd)])


def _draw_path(rng: np.random.Generator, size) -> RoomPath:
    X, Y, _ = size
    band = rng.uniform(0.9, 1.2, 2)  # floor between the outer loop and the walls
    t0 = float(rng.uniform(0.26, 0.34))  # looking out for about a loop: every wall, near
    return RoomPath(center=(X / 2 + rng.uniform(-0.15, 0.15), Y / 2 + rng.uniform(-0.15, 0.15)),
                    half=(X / 2 - band[0], Y / 2 - band[1]), inset=float(rng.uniform(0.25, 0.5)),
                    power=float(rng.uniform(2.0, 3.5)), theta0=float(rng.uniform(0, 2 * np.pi)),
                    direction=float(rng.choice([-1.0, 1.0])),
                    height=float(rng.uniform(*EYE_HEIGHT_RANGE)),
                    t_out=(t0, t0 + float(rng.uniform(0.46, 0.52))),
                    wobble=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 3)))


# ---- furniture, in object frames -----------------------------------------------------------
def _chair(b: Builder, pose, look: Look, legs: Look):
    lab = b.new_object("chair")
    b.add(prim.BOX, (0, 0, 0.44), (0.22, 0.22, 0.025), look, lab, pose=pose)
    b.add(prim.BOX, (0, -0.2, 0.6925), (0.22, 0.02, 0.2275), look, lab, pose=pose)
    for sx in (-0.19, 0.19):
        for sy in (-0.19, 0.19):
            b.add(prim.CYLINDER, (sx, sy, 0.2075), (0.018, 0.018, 0.2075), legs, lab, pose=pose)


def _table(b: Builder, pose, look: Look, *, half=(0.6, 0.4), height=0.77, round_legs=False):
    lab = b.new_object("table")
    hx, hy = half
    b.add(prim.BOX, (0, 0, height - 0.02), (hx, hy, 0.02), look, lab, pose=pose)
    leg_h = (height - 0.04) / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (hx - 0.06), sy * (hy - 0.06), leg_h)
            if round_legs:
                b.add(prim.CYLINDER, c, (0.025, 0.025, leg_h), look, lab, pose=pose)
            else:
                b.add(prim.BOX, c, (0.03, 0.03, leg_h), look, lab, pose=pose)


def _sofa(b: Builder, pose, look: Look, *, half_width=1.0):
    """A sofa; with half_width ~0.4 it is an armchair, a sofa that looks like a chair."""
    lab = b.new_object("sofa")
    w = half_width
    b.add(prim.BOX, (0, 0.08, 0.22), (w, 0.37, 0.22), look, lab, pose=pose)
    b.add(prim.BOX, (0, -0.37, 0.425), (w, 0.08, 0.425), look, lab, pose=pose)
    for sx in (-w - 0.09, w + 0.09):
        b.add(prim.BOX, (sx, 0, 0.31), (0.09, 0.45, 0.31), look, lab, pose=pose)


def _cabinet(b: Builder, pose, look: Look, handle: Look, *, height=1.8):
    lab = b.new_object("cabinet")
    b.add(prim.BOX, (0, 0, height / 2), (0.3, 0.22, height / 2), look, lab, pose=pose)
    for sx in (-0.05, 0.05):
        b.add(prim.BOX, (sx, 0.235, 0.55 * height), (0.015, 0.015, 0.12), handle, lab, pose=pose)


def _sideboard(b: Builder, pose, look: Look, handle: Look, *, half_width=0.6):
    lab = b.new_object("cabinet")
    b.add(prim.BOX, (0, 0, 0.4), (half_width, 0.2, 0.4), look, lab, pose=pose)
    for sx in (-half_width / 2, half_width / 2):
        b.add(prim.BOX, (sx, 0.215, 0.6), (0.1, 0.015, 0.015), handle, lab, pose=pose)


def _bed(b: Builder, pose, wood: Look, cover: Look, pillow: Look, *, half_width=0.75):
    """A bed with its headboard at the back (-y), the way beds stand against a wall."""
    lab = b.new_object("bed")
    w = half_width
    b.add(prim.BOX, (0, 0.03, 0.15), (w, 0.97, 0.15), wood, lab, pose=pose)
    b.add(prim.BOX, (0, 0.05, 0.4), (w - 0.03, 0.93, 0.1), cover, lab, pose=pose)
    b.add(prim.BOX, (0, -0.97, 0.5), (w, 0.03, 0.5), wood, lab, pose=pose)
    b.add(prim.BOX, (0, -0.72, 0.56), (0.6 * w, 0.17, 0.06), pillow, lab, pose=pose)


def _lamp(b: Builder, pose, z0: float, height: float, shade_r: float, metal: Look, shade: Look):
    lab = b.new_object("lamp")
    shade_h = 0.2 * height
    pole_h = height - shade_h - 0.02
    b.add(prim.CYLINDER, (0, 0, z0 + 0.01), (0.5 * shade_r + 0.04, 0, 0.01), metal, lab, pose=pose)
    b.add(prim.CYLINDER, (0, 0, z0 + 0.02 + pole_h / 2), (0.013, 0, pole_h / 2), metal, lab,
          pose=pose)
    b.add(prim.CYLINDER, (0, 0, z0 + height - shade_h / 2), (shade_r, 0, shade_h / 2), shade,
          lab, pose=pose)


def _plant(b: Builder, pose, pot: Look, leaves: Look, *, crown_r=0.3):
    lab = b.new_object("plant")
    b.add(prim.CYLINDER, (0, 0, 0.15), (0.16, 0, 0.15), pot, lab, pose=pose)
    b.add(prim.SPHERE, (0, 0, 0.3 + crown_r), (crown_r, crown_r, crown_r), leaves, lab,
          pose=pose)


def _box(b: Builder, pose, z0: float, half, look: Look):
    lab = b.new_object("box")
    b.add(prim.BOX, (0, 0, z0 + half[2]), half, look, lab, pose=pose)


# ---- furniture groups, built at the group origin facing `yaw` ------------------------------
@dataclasses.dataclass(frozen=True)
class _Style:
    """Looks one room shares: a matching chair set, the metal of legs and handles."""

    chair: Look
    chair_family: str
    legs: Look
    handle: Look


def _dining(b: Builder, yaw: float, st: _Style):
    """A table with 2-6 chairs (two on one side touch) and often a box hidden under it."""
    rng = b.rng
    hx, hy = rng.uniform(0.5, 0.75), rng.uniform(0.36, 0.5)
    _table(b, compose(yaw, 0, 0), mat.for_class(rng, "table"), half=(hx, hy),
           height=rng.uniform(0.72, 0.78), round_legs=bool(rng.random() < 0.3))
    slots = rng.permutation(["S", "S", "N", "N", "W", "E"])[:int(rng.integers(2, 7))]
    odd = int(rng.integers(len(slots))) if rng.random() < 0.3 else -1  # one odd chair
    k = 0
    for side, (ox, oy, cyaw, along) in {"S": (0, -hy - 0.16, 0.0, 0), "N": (0, hy + 0.16, np.pi, 0),
                                        "W": (-hx - 0.16, 0, -np.pi / 2, 1),
                                        "E": (hx + 0.16, 0, np.pi / 2, 1)}.items():
        count = int((slots == side).sum())
        offsets = [-0.225, 0.225] if count == 2 else [rng.uniform(-0.1, 0.1)] * count
        for off in offsets:
            x, y = (ox, oy + off) if along else (ox + off, oy)
            look = mat.for_class(rng, "chair") if k == odd else mat.variant(rng, st.chair)
            turn = 0.0 if count == 2 else rng.uniform(-0.15, 0.15)  # a touching pair is aligned
            _chair(b, compose(yaw, x, y, cyaw + turn), look, st.legs)
            k += 1
    if rng.random() < 0.75:  # a box under the table, partly hidden by it
        half = (rng.uniform(0.14, 0.2), rng.uniform(0.12, 0.16), rng.uniform(0.12, 0.17))
        x = rng.uniform(-1, 1) * max(hx - 0.12 - half[0] * 1.2, 0.0)
        y = rng.uniform(-1, 1) * max(hy - 0.14 - half[1] * 1.2, 0.0)
        _box(b, compose(yaw, x, y, rng.uniform(-0.2, 0.2)), 0.0, half, mat.for_class(rng, "box"))


def _living(b: Builder, yaw: float, st: _Style):
    """A sofa, often a low coffee table in front and a floor lamp beside it."""
    rng = b.rng
    w = rng.uniform(0.8, 1.1)
    _sofa(b, compose(yaw, 0, 0), mat.for_class(rng, "sofa"), half_width=w)
    if rng.random() < 0.7:
        half = (rng.uniform(0.4, 0.55), rng.uniform(0.25, 0.3))
        _table(b, compose(yaw, rng.uniform(-0.1, 0.1), 0.45 + 0.3 + half[1]),
               mat.for_class(rng, "table"), half=half, height=rng.uniform(0.4, 0.45),
               round_legs=bool(rng.random() < 0.6))
    if rng.random() < 0.6:
        _floor_lamp(b, compose(yaw, rng.choice([-1, 1]) * (w + 0.5), -0.2), st)


def _floor_lamp(b: Builder, pose, st: _Style):
    rng = b.rng
    _lamp(b, pose, 0.0, rng.uniform(1.5, 1.8), rng.uniform(0.17, 0.22), st.legs,
          mat.for_class(rng, "lampshade"))


def _lamp_alone(b: Builder, yaw: float, st: _Style):
    _floor_lamp(b, compose(yaw, 0, 0), st)


def _cabinets(b: Builder, yaw: float, st: _Style):
    """Two or three identical tall cabinets side by side, 1 cm apart: touching look-alikes."""
    rng = b.rng
    n = 2 if rng.random() < 0.7 else 3
    look, height = mat.for_class(rng, "cabinet"), rng.uniform(1.6, 2.0)
    for k in range(n):
        _cabinet(b, compose(yaw, 0.61 * (k - (n - 1) / 2), 0),
                 mat.variant(rng, look, hue=0.004, value=0.02), st.handle, height=height)


def _sideboard_group(b: Builder, yaw: float, st: _Style):
    rng = b.rng
    _sideboard(b, compose(yaw, 0, 0), mat.for_class(rng, "cabinet"), st.handle,
               half_width=rng.uniform(0.5, 0.8))


def _bed_group(b: Builder, yaw: float, st: _Style):
    """A single or double bed, often a nightstand (a box) with a table lamp on it."""
    rng = b.rng
    w = 0.5 if rng.random() < 0.35 else rng.uniform(0.72, 0.82)
    _bed(b, compose(yaw, 0, 0), mat.for_class(rng, "bed"), mat.for_class(rng, "bedding"),
         mat.draw(rng, "linen"), half_width=w)
    if rng.random() < 0.8:
        side = rng.choice([-1, 1])
        pose = compose(yaw, side * (w + 0.28), -0.76)
        _box(b, pose, 0.0, (0.22, 0.2, 0.22), mat.for_class(rng, "box"))
        if rng.random() < 0.8:
            _lamp(b, pose, 0.44, rng.uniform(0.4, 0.5), rng.uniform(0.11, 0.14), st.legs,
                  mat.for_class(rng, "lampshade"))


def _boxes(b: Builder, yaw: float, st: _Style):
    """2-4 boxes: two look-alikes touching, then one on top and one more beside."""
    rng = b.rng
    n = int(rng.integers(2, 5))
    look = mat.for_class(rng, "box")
    hx, hy, hz = rng.uniform(0.2, 0.28), rng.uniform(0.18, 0.24), rng.uniform(0.16, 0.22)
    for sx in (-1, 1):
        _box(b, compose(yaw, sx * (hx + 0.005), 0), 0.0, (hx, hy, hz),
             mat.variant(rng, look, hue=0.005, value=0.03))
    if n >= 3:
        top = (rng.uniform(0.13, 0.18), rng.uniform(0.12, 0.16), rng.uniform(0.1, 0.15))
        _box(b, compose(yaw, rng.uniform(-0.5, 0.5) * hx, rng.uniform(-0.03, 0.03),
                        rng.uniform(-0.3, 0.3)), 2 * hz + 0.005, top, mat.for_class(rng, "box"))
    if n >= 4:
        side = (rng.uniform(0.14, 0.2), rng.uniform(0.12, 0.18), rng.uniform(0.1, 0.16))
        _box(b, compose(yaw, rng.choice([-1, 1]) * (2 * hx + side[0] + 0.015), 0), 0.0, side,
             mat.variant(rng, look))


def _armchair(b: Builder, yaw: float, st: _Style):
    """A one-seat sofa; covered like the chairs when they are fabric (chair vs sofa)."""
    rng = b.rng
    look = (mat.variant(rng, st.chair) if st.chair_family == "fabric"
            else mat.draw(rng, "fabric"))
    _sofa(b, compose(yaw, 0, 0), look, half_width=rng.uniform(0.35, 0.45))


def _lone_chair(b: Builder, yaw: float, st: _Style):
    """A chair of the dining set, away from the table: a look-alike on its own."""
    _chair(b, compose(yaw, 0, 0, b.rng.uniform(-0.2, 0.2)), mat.variant(b.rng, st.chair), st.legs)


def _plant_group(b: Builder, yaw: float, st: _Style):
    rng = b.rng
    _plant(b, compose(yaw, 0, 0, rng.uniform(-1, 1)), mat.for_class(rng, "pot"),
           mat.for_class(rng, "plant"), crown_r=rng.uniform(0.22, 0.34))


# name, builder, where it stands (center | wall), probability, classes it brings
GROUPS = (
    ("dining", _dining, "center", 0.85, ("table", "chair", "box")),
    ("bed", _bed_group, "wall", 0.45, ("bed", "box", "lamp")),
    ("living", _living, "wall", 0.7, ("sofa", "table", "lamp")),
    ("cabinets", _cabinets, "wall", 0.75, ("cabinet",)),
    ("boxes", _boxes, "wall", 0.75, ("box",)),
    ("sideboard", _sideboard_group, "wall", 0.4, ("cabinet",)),
    ("armchair", _armchair, "wall", 0.55, ("sofa",)),
    ("lone_chair", _lone_chair, "wall", 0.5, ("chair",)),
    ("floor_lamp", _lamp_alone, "wall", 0.35, ("lamp",)),
    ("plant", _plant_group, "wall", 0.65, ("plant",)),
    ("plant", _plant_group, "wall", 0.5, ("plant",)),
    ("plant", _plant_group, "free", 0.3, ("plant",)),
)
MIN_THING_CLASSES = 5
MIN_INSTANCES = 10


# ---- placement --------------------------------------------------------------------------
class _Floor:
    """What is taken: part boxes of the placed groups, and the sampled camera path."""

    def __init__(self, size, path_eyes: np.ndarray):
        self.size, self.eyes = np.asarray(size, np.float64), path_eyes
        self.lo, self.hi = np.zeros((0, 3)), np.zeros((0, 3))

    def fits(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Whether part boxes lo, hi [P, 3] stay in the room, clear of groups and cameras."""
        if (lo[:, :2] < 0.01).any() or (hi[:, :2] > self.size[:2] - 0.01).any():
            return False
        g = GROUP_GAP_M
        if ((lo[:, None] - g < self.hi[None]) & (hi[:, None] + g > self.lo[None])).all(-1).any():
            return False
        m = CAMERA_CLEARANCE_M + PLACE_MARGIN_M
        p = self.eyes[:, None, :]
        return not ((p >= lo - m) & (p <= hi + m)).all(-1).any()

    def take(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.lo, self.hi = np.concatenate([self.lo, lo]), np.concatenate([self.hi, hi])


WALL_YAWS = (0.0, np.pi, -np.pi / 2, np.pi / 2)  # facing in from the south, north, west, east


def _place(b: Builder, floor: _Floor, build, where: str, st: _Style, center) -> bool:
    """Build a group and move it to the first free spot tried; roll it back if none is."""
    rng, (X, Y, _) = b.rng, floor.size
    options = ([(int(w), WALL_YAWS[int(w)]) for w in rng.permutation(4)] if where == "wall"
               else [(-1, rng.uniform(-np.pi, np.pi) if where == "free"
                      else (np.pi / 2) * int(rng.integers(2)) + rng.normal(0, 0.08))
                     for _ in range(3)])
    for wall, yaw in options:
        mark = b.mark()
        build(b, yaw, st)
        lo, hi = prim.PartSet.pack(b.parts[mark[0]:]).aabb()
        glo, ghi = lo.min(0), hi.max(0)
        mid, half = (glo + ghi) / 2, (ghi - glo) / 2
        for k in range(20):
            if wall >= 0:  # back against the wall, somewhere along it
                along = 0 if wall < 2 else 1
                length = (X, Y)[along]
                if 2 * half[along] > length - 0.04:
                    break
                s = rng.uniform(0.02 + half[along], length - 0.02 - half[along])
                d = np.zeros(2)
                d[along] = s - mid[along]
                d[1 - along] = {0: 0.01 - glo[1], 1: Y - 0.01 - ghi[1],
                                2: 0.01 - glo[0], 3: X - 0.01 - ghi[0]}[wall]
            else:  # free: near the loop's centre first, then anywhere
                spread = 0.3 if where == "center" and k < 12 else 10.0
                target = (np.asarray(center) + rng.normal(0, 0.3, 2) if spread < 1
                          else rng.uniform(half[:2], [X - half[0], Y - half[1]]))
                d = target - mid[:2]
            shift = np.r_[d, 0.0]
            if floor.fits(lo + shift, hi + shift):
                b.shift(mark[0], d[0], d[1])
                floor.take(lo + shift, hi + shift)
                return True
        b.rollback(mark)
    return False


@dataclasses.dataclass
class RoomLayout:
    """One seed's room: its size (metres), camera path, parts and the groups placed."""

    size: tuple[float, float, float]
    path: RoomPath
    parts: list
    groups: list


def _shell(b: Builder, size):
    """Four walls, floor and ceiling (quads seen from inside), materials drawn."""
    X, Y, Z = size
    rng = b.rng
    wall, lab = mat.for_class(rng, "wall"), b.new_object("wall")
    for c, xa, half in (((0, Y / 2, Z / 2), (0, 1, 0), (Y / 2, Z / 2)),
                        ((X, Y / 2, Z / 2), (0, 1, 0), (Y / 2, Z / 2)),
                        ((X / 2, 0, Z / 2), (1, 0, 0), (X / 2, Z / 2)),
                        ((X / 2, Y, Z / 2), (1, 0, 0), (X / 2, Z / 2))):
        b.add(prim.QUAD, c, (*half, 0.0), wall, lab, R=prim.axes_matrix(xa, (0, 0, 1)))
    b.add(prim.QUAD, (X / 2, Y / 2, 0), (X / 2, Y / 2, 0), mat.for_class(rng, "floor"),
          b.new_object("floor"))
    b.add(prim.QUAD, (X / 2, Y / 2, Z), (X / 2, Y / 2, 0), mat.for_class(rng, "ceiling"),
          b.new_object("ceiling"))


def room_layout(classes: ClassRegistry, rng: np.random.Generator) -> RoomLayout:
    """Draw a room: size, camera path, which groups, their materials and places."""
    size = tuple(float(rng.uniform(*r)) for r in ROOM_RANGES)
    path = _draw_path(rng, size)
    b = Builder(classes, rng)
    _shell(b, size)
    chair_family = mat.family_of(rng, "chair")
    st = _Style(chair=mat.draw(rng, chair_family), chair_family=chair_family,
                legs=mat.for_class(rng, "frame"), handle=mat.draw(rng, "metal"))
    present = rng.random(len(GROUPS)) < [g[3] for g in GROUPS]
    # keep the hard cases in every room: touching look-alikes, enough classes
    if not present[[3, 4]].any():
        present[3 + int(rng.integers(2))] = True
    floor = _Floor(size, path.at(np.linspace(0.0, 1.0, PATH_SAMPLES))[0])
    placed = [False] * len(GROUPS)

    def place(i):
        placed[i] = _place(b, floor, GROUPS[i][1], GROUPS[i][2], st, path.center)

    for i in np.flatnonzero(present):
        place(int(i))
    for i in rng.permutation(len(GROUPS)):  # too few classes or instances: add groups
        have = {classes.names[p.semantic - 1] for p in b.parts if p.instance}
        if len(have) >= MIN_THING_CLASSES and b.next_instance - 1 >= MIN_INSTANCES:
            break
        if not placed[i] and (not set(GROUPS[i][4]) <= have
                              or b.next_instance - 1 < MIN_INSTANCES):
            place(int(i))
    return RoomLayout(size, path, b.parts, [g[0] for g, p in zip(GROUPS, placed) if p])


def room_parts(classes: ClassRegistry, rng: np.random.Generator) -> list[prim.Part]:
    """All parts of the room drawn from `rng` (make_room draws them first from its seed)."""
    return room_layout(classes, rng).parts


def room_trajectory(num_frames: int, layout: RoomLayout) -> np.ndarray:
    """c2w float64 [N, 4, 4] along the layout's two loops (looking in, out, then in again).

    Looking in sees the middle group from every side (and the far walls behind it); the
    looking-out stretch faces the furniture along the walls; the last stretch comes back,
    so every object is seen again after a long gap. Yaw and pitch oscillate.
    """
    return _poses(*layout.path.at((np.arange(num_frames) + 0.5) / num_frames))


def offpath_poses(count: int, layout: RoomLayout, parts: prim.PartSet,
                  rng: np.random.Generator) -> np.ndarray:
    """c2w float64 [count, 4, 4]: views from places and heights the training loop never has.

    Eyes at `OFFPATH_HEIGHTS` (alternating), >= 0.4 m (in plan) from the loop where the
    room allows, `CAMERA_CLEARANCE_M` from every part; each looks at a thing.
    """
    X, Y, _ = layout.size
    gx, gy = np.meshgrid(np.arange(0.3, X - 0.29, 0.1), np.arange(0.3, Y - 0.29, 0.1))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    eyes_path = layout.path.at(np.linspace(0.0, 1.0, PATH_SAMPLES))[0][:, :2]
    off = np.min(np.linalg.norm(grid[:, None] - eyes_path[None, ::4], axis=-1), axis=1)
    thing = parts.instance > 0
    targets = np.stack([parts.center[parts.instance == k].mean(0)
                        for k in np.unique(parts.instance[thing])])
    poses = []
    for k in range(count):
        z = OFFPATH_HEIGHTS[k % len(OFFPATH_HEIGHTS)]
        pts = np.c_[grid, np.full(len(grid), z)]
        ok = ~parts.inside_aabbs(pts, margin=CAMERA_CLEARANCE_M + PLACE_MARGIN_M)
        far = ok & (off >= 0.4)
        pick = far if far.any() else ok
        if not pick.any():
            raise ValueError(f"room generator: no free place for an off-path view at {z} m")
        eye = pts[rng.choice(np.flatnonzero(pick))]
        dist = np.linalg.norm(targets[:, :2] - eye[:2], axis=1)
        cand = np.flatnonzero(dist >= 0.8)
        target = targets[rng.choice(cand) if cand.size else int(dist.argmax())]
        view = target - eye
        yaw = np.arctan2(view[1], view[0]) + rng.uniform(-0.35, 0.35)
        pitch = np.clip(np.arctan2(view[2], np.linalg.norm(view[:2])), -0.9, 0.4)
        poses.append(_poses(eye[None], np.array([yaw]), np.array([pitch]))[0])
    return np.stack(poses)


def make_room(synthetic_cfg, *, seed: int) -> Scene:
    """The room Scene with rgb, depth, GT labels, the labelled GT mesh and off-path views.

    `synthetic_cfg` is config.data.synthetic (num_frames, height, width, fov_deg,
    mesh_subdivisions, offpath_frames); the same seed gives the same scene, bit for bit.
    """
    n, h, w = int(synthetic_cfg.num_frames), int(synthetic_cfg.height), int(synthetic_cfg.width)
    n_off = int(synthetic_cfg.offpath_frames)
    if n < 1 or h < 2 or w < 2:
        raise ValueError(f"data.synthetic: num_frames >= 1 and height, width >= 2 needed, "
                         f"got {n}, {h}, {w}")
    if n_off < 0:
        raise ValueError(f"data.synthetic.offpath_frames must be >= 0, got {n_off}")
    subdiv = int(synthetic_cfg.mesh_subdivisions)
    if subdiv < 0:
        raise ValueError(f"data.synthetic.mesh_subdivisions must be >= 0, got {subdiv}")
    rng = np.random.default_rng(seed)
    classes = ClassRegistry.from_specs(ROOM_CLASSES)
    layout = room_layout(classes, rng)
    parts = prim.PartSet.pack(layout.parts)
    c2w = room_trajectory(n, layout)
    K = raycast.intrinsics_from_fov(h, w, float(synthetic_cfg.fov_deg))
    mesh = prim.labelled_mesh(parts, max_edge=BASE_EDGE_M / 2 ** subdiv)
    c2w_off = offpath_poses(n_off, layout, parts, rng) if n_off else None
    return raycast.generated_scene(
        parts, K, c2w, c2w_off, lambda p, k, c: raycast.render_frames(p, k, c, h, w),
        clearance_m=CAMERA_CLEARANCE_M, generator="room", seed=seed, classes=classes,
        gt_mesh=mesh, outdoor=False, source=f"synthetic_room(seed={seed})")
