"""The built-in indoor room: furniture of 8 thing classes, a two-loop camera path, ground truth.

World frame: metres, z up, the room spans [0, 6] x [0, 5] x [0, 2.8]. Objects are built in
their own frame (x right, y = the way the object faces, z up) and placed by (x, y, yaw).
Instance ids are 1..N in creation order, stuff (wall, floor, ceiling) has instance 0. The
layout is fixed in structure (chairs around a table, two cabinets side by side, boxes
stacked and under the table) and jittered in position, pose and colour by the seed.
"""

from __future__ import annotations

import numpy as np

from panrecon_jax.data import primitives as prim
from panrecon_jax.data import raycast
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.layout import Builder, Look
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
ROOM_SIZE = (6.0, 5.0, 2.8)  # metres, x y z
EYE_HEIGHT = 1.5
CAMERA_CLEARANCE_M = 0.25  # no camera within this of any part's bounding box
BASE_EDGE_M = 0.2  # GT mesh edge length before `mesh_subdivisions` halvings


# ---- furniture, in object frames -----------------------------------------------------------
def _chair(b: Builder, pose, look: Look, metal: Look):
    lab = b.new_object("chair")
    b.add(prim.BOX, (0, 0, 0.44), (0.22, 0.22, 0.025), look, lab, pose=pose)
    b.add(prim.BOX, (0, -0.2, 0.6925), (0.22, 0.02, 0.2275), look, lab, pose=pose)
    for sx in (-0.19, 0.19):
        for sy in (-0.19, 0.19):
            b.add(prim.CYLINDER, (sx, sy, 0.2075), (0.018, 0.018, 0.2075), metal, lab, pose=pose)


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


def _sofa(b: Builder, pose, look: Look):
    lab = b.new_object("sofa")
    b.add(prim.BOX, (0, 0.08, 0.22), (1.0, 0.37, 0.22), look, lab, pose=pose)
    b.add(prim.BOX, (0, -0.37, 0.425), (1.0, 0.08, 0.425), look, lab, pose=pose)
    for sx in (-1.09, 1.09):
        b.add(prim.BOX, (sx, 0, 0.31), (0.09, 0.45, 0.31), look, lab, pose=pose)


def _cabinet(b: Builder, pose, look: Look, handle: Look):
    lab = b.new_object("cabinet")
    b.add(prim.BOX, (0, 0, 0.9), (0.3, 0.22, 0.9), look, lab, pose=pose)
    for sx in (-0.05, 0.05):
        b.add(prim.BOX, (sx, 0.235, 1.0), (0.015, 0.015, 0.12), handle, lab, pose=pose)


def _sideboard(b: Builder, pose, look: Look, handle: Look):
    lab = b.new_object("cabinet")
    b.add(prim.BOX, (0, 0, 0.4), (0.6, 0.2, 0.4), look, lab, pose=pose)
    for sx in (-0.3, 0.3):
        b.add(prim.BOX, (sx, 0.215, 0.6), (0.1, 0.015, 0.015), handle, lab, pose=pose)


def _bed(b: Builder, pose, wood: Look, cover: Look, pillow: Look):
    lab = b.new_object("bed")
    b.add(prim.BOX, (-0.03, 0, 0.15), (0.97, 0.75, 0.15), wood, lab, pose=pose)
    b.add(prim.BOX, (-0.05, 0, 0.4), (0.93, 0.72, 0.1), cover, lab, pose=pose)
    b.add(prim.BOX, (0.97, 0, 0.5), (0.03, 0.75, 0.5), wood, lab, pose=pose)
    b.add(prim.BOX, (0.72, 0, 0.56), (0.17, 0.45, 0.06), pillow, lab, pose=pose)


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


def room_parts(classes: ClassRegistry, rng: np.random.Generator) -> list[prim.Part]:
    """All parts of the room (stuff shell and furniture), jittered by `rng`."""
    b = Builder(classes, rng)
    X, Y, Z = ROOM_SIZE
    jit = lambda s=0.06: rng.uniform(-s, s)  # noqa: E731
    # Stuff: the shell as four walls, floor and ceiling (quads, seen from inside).
    wall = b.look(prim.NOISE, (0.86, 0.83, 0.76), (0.74, 0.71, 0.64), 0.25)
    lab = b.new_object("wall")
    for c, xa, size in (((0, Y / 2, Z / 2), (0, 1, 0), (Y / 2, Z / 2)),
                        ((X, Y / 2, Z / 2), (0, 1, 0), (Y / 2, Z / 2)),
                        ((X / 2, 0, Z / 2), (1, 0, 0), (X / 2, Z / 2)),
                        ((X / 2, Y, Z / 2), (1, 0, 0), (X / 2, Z / 2))):
        b.add(prim.QUAD, c, (*size, 0.0), wall, lab, R=prim.axes_matrix(xa, (0, 0, 1)))
    floor = b.look(prim.CHECKER, (0.56, 0.5, 0.44), (0.36, 0.31, 0.27), 0.5)
    b.add(prim.QUAD, (X / 2, Y / 2, 0), (X / 2, Y / 2, 0), floor, b.new_object("floor"))
    ceiling = b.look(prim.NOISE, (0.95, 0.95, 0.93), (0.85, 0.85, 0.84), 0.4)
    b.add(prim.QUAD, (X / 2, Y / 2, Z), (X / 2, Y / 2, 0), ceiling, b.new_object("ceiling"))

    metal = b.look(prim.SOLID, (0.25, 0.25, 0.27), (0.25, 0.25, 0.27), 1.0)
    # Dining group: a table, two touching chairs on the south side, two on the north, one
    # at the west end; a box hidden under the table. Three chairs share one look.
    tx, ty = 3.4 + jit(), 2.7 + jit()
    _table(b, (tx, ty, 0.0), b.look(prim.STRIPES, (0.76, 0.6, 0.4), (0.64, 0.49, 0.31), 0.04))
    wood_chair = b.look(prim.STRIPES, (0.55, 0.35, 0.2), (0.42, 0.25, 0.13), 0.03)
    red_chair = b.look(prim.CHECKER, (0.78, 0.16, 0.12), (0.92, 0.86, 0.8), 0.08)
    _chair(b, (tx - 0.225, ty - 0.52, 0.0), wood_chair, metal)
    _chair(b, (tx + 0.225, ty - 0.52, 0.0), wood_chair, metal)
    _chair(b, (tx - 0.3, ty + 0.52, np.pi + jit(0.15)), wood_chair, metal)
    _chair(b, (tx + 0.3, ty + 0.52, np.pi + jit(0.15)), red_chair, metal)
    _chair(b, (tx - 0.72, ty + jit(0.05), -np.pi / 2),
           b.look(prim.NOISE, (0.2, 0.5, 0.55), (0.1, 0.3, 0.35), 0.05), metal)
    _box(b, (tx + 0.15, ty + 0.1, 0.2 + jit(0.1)), 0.0, (0.18, 0.15, 0.16),
         b.look(prim.CHECKER, (0.3, 0.55, 0.25), (0.2, 0.4, 0.18), 0.06))
    # Living corner: sofa against the west wall, coffee table, floor lamp, plant.
    sy = 2.4 + jit()
    _sofa(b, (0.5, sy, -np.pi / 2), b.look(prim.NOISE, (0.2, 0.3, 0.62), (0.32, 0.44, 0.78), 0.04))
    _table(b, (1.55 + jit(0.04), sy + jit(0.1), np.pi / 2 + jit(0.1)),
           b.look(prim.NOISE, (0.24, 0.19, 0.17), (0.42, 0.34, 0.3), 0.05),
           half=(0.5, 0.3), height=0.42, round_legs=True)
    shade = b.look(prim.NOISE, (0.96, 0.9, 0.7), (0.85, 0.78, 0.58), 0.03)
    _lamp(b, (0.32, 3.9 + jit(0.04), 0.0), 0.0, 1.72, 0.2, metal, shade)
    pot = b.look(prim.STRIPES, (0.72, 0.36, 0.2), (0.6, 0.28, 0.15), 0.05)
    leaves = b.look(prim.NOISE, (0.1, 0.42, 0.1), (0.3, 0.68, 0.22), 0.06)
    _plant(b, (0.45 + jit(0.03), 0.45 + jit(0.03), jit(1.0)), pot, leaves, crown_r=0.3)
    # North wall: two identical cabinets side by side (1 cm apart), a plant in the corner.
    cab = b.look(prim.CHECKER, (0.86, 0.86, 0.81), (0.7, 0.72, 0.7), 0.15)
    handle = b.look(prim.SOLID, (0.55, 0.55, 0.6), (0.55, 0.55, 0.6), 1.0)
    cx = 4.1 + jit()
    _cabinet(b, (cx, 4.76, np.pi), cab, handle)
    _cabinet(b, (cx + 0.61, 4.76, np.pi), cab, handle)
    _plant(b, (5.55, 4.6, jit(1.0)), pot, leaves, crown_r=0.28)
    _chair(b, (1.8 + jit(), 4.6, np.pi + jit(0.2)), wood_chair, metal)  # a look-alike, alone
    # East wall: a low sideboard (a cabinet that looks unlike the tall pair).
    _sideboard(b, (5.78, 3.0 + jit(0.1), np.pi / 2),
               b.look(prim.STRIPES, (0.45, 0.3, 0.18), (0.36, 0.23, 0.13), 0.06), handle)
    # Bed in the south-east corner, headboard on the east wall; nightstand box with a lamp.
    _bed(b, (4.98, 0.8 + jit(0.04), 0.0), b.look(prim.STRIPES, (0.5, 0.33, 0.2), (0.4, 0.25, 0.14),
                                                 0.05),
         b.look(prim.CHECKER, (0.9, 0.9, 0.95), (0.58, 0.68, 0.9), 0.2),
         b.look(prim.SOLID, (0.97, 0.97, 0.97), (0.97, 0.97, 0.97), 1.0))
    nx, ny = 5.74, 1.84
    _box(b, (nx, ny, jit(0.2)), 0.0, (0.22, 0.22, 0.22),
         b.look(prim.STRIPES, (0.82, 0.8, 0.74), (0.66, 0.64, 0.58), 0.06))
    _lamp(b, (nx, ny, 0.0), 0.44, 0.44, 0.13, metal,
          b.look(prim.CHECKER, (0.95, 0.75, 0.4), (0.85, 0.55, 0.3), 0.04))
    # Against the south wall: two look-alike cardboard boxes touching, a third on top.
    card = b.look(prim.NOISE, (0.72, 0.56, 0.36), (0.58, 0.43, 0.26), 0.05)
    bx = 2.0 + jit()
    _box(b, (bx, 0.3, 0.0), 0.0, (0.25, 0.22, 0.2), card)
    _box(b, (bx + 0.51, 0.3, 0.0), 0.0, (0.25, 0.22, 0.2), card)
    _box(b, (bx + 0.05, 0.3, 0.35 + jit(0.1)), 0.4, (0.17, 0.15, 0.15),
         b.look(prim.STRIPES, (0.25, 0.35, 0.7), (0.85, 0.85, 0.85), 0.05))
    _plant(b, (3.3 + jit(0.05), 0.36, jit(1.0)), pot, leaves, crown_r=0.3)
    return b.parts


def room_trajectory(num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """c2w float64 [N, 4, 4]: two loops, looking in at the room's middle, out, then in again.

    Eye height ~1.5 m. Looking in sees the dining group from every side (and the far walls
    behind it); the smaller looking-out stretch faces the furniture along the walls; the
    last stretch comes back to the dining group, so every object is seen again after a long
    gap. Small yaw and pitch oscillations vary the views.
    """
    X, Y, _ = ROOM_SIZE
    t = (np.arange(num_frames) + 0.5) / num_frames
    theta = rng.uniform(0, 2 * np.pi) + 4 * np.pi * t
    ramp = lambda x: np.clip(x, 0, 1) ** 2 * (3 - 2 * np.clip(x, 0, 1))  # noqa: E731
    s = ramp((t - 0.36) / 0.1) - ramp((t - 0.8) / 0.1)  # looking in (0), out (1), in again
    rx, ry = 2.0 - 0.5 * s, 1.5 - 0.5 * s
    eye = np.stack([X / 2 + rx * np.cos(theta), Y / 2 + ry * np.sin(theta),
                    EYE_HEIGHT + 0.07 * np.sin(2 * np.pi * 3 * t)], 1)
    yaw = theta + np.pi * (1 - s) + 0.3 * np.sin(2 * np.pi * 7 * t)
    # looking in: now and then up at the far wall and the ceiling; looking out: down at
    # the furniture along the walls
    pitch = -(0.3 * (1 - s) + 0.4 * s) + 0.13 * np.sin(2 * np.pi * 5 * t)
    fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1)
    return np.stack([raycast.look_at(e, e + f) for e, f in zip(eye, fwd)])


def make_room(synthetic_cfg, *, seed: int) -> Scene:
    """The room Scene with rgb, depth, GT labels and the labelled GT mesh, from `seed`.

    `synthetic_cfg` is config.data.synthetic (num_frames, height, width, fov_deg,
    mesh_subdivisions); the same seed gives the same scene, bit for bit.
    """
    n, h, w = int(synthetic_cfg.num_frames), int(synthetic_cfg.height), int(synthetic_cfg.width)
    if n < 1 or h < 2 or w < 2:
        raise ValueError(f"data.synthetic: num_frames >= 1 and height, width >= 2 needed, "
                         f"got {n}, {h}, {w}")
    rng = np.random.default_rng(seed)
    classes = ClassRegistry.from_specs(ROOM_CLASSES)
    parts = prim.PartSet.pack(room_parts(classes, rng))
    c2w = room_trajectory(n, rng)
    bad = np.flatnonzero(parts.inside_aabbs(c2w[:, :3, 3], margin=CAMERA_CLEARANCE_M))
    if bad.size:
        raise ValueError(f"room generator (seed {seed}): cameras {bad[:10].tolist()} are "
                         f"within {CAMERA_CLEARANCE_M} m of an object")
    K = raycast.intrinsics_from_fov(h, w, float(synthetic_cfg.fov_deg))
    frames = raycast.render_frames(parts, K, c2w, h, w)
    subdiv = int(synthetic_cfg.mesh_subdivisions)
    if subdiv < 0:
        raise ValueError(f"data.synthetic.mesh_subdivisions must be >= 0, got {subdiv}")
    mesh = prim.labelled_mesh(parts, max_edge=BASE_EDGE_M / 2 ** subdiv)
    return Scene(rgb=frames["rgb"], depth=frames["depth"], K=K, c2w=c2w,
                 names=[f"frame-{i:06d}" for i in range(n)], classes=classes,
                 semantic=frames["semantic"], instance=frames["instance"], gt_mesh=mesh,
                 name="synthetic_room", outdoor=False, source=f"synthetic_room(seed={seed})")
