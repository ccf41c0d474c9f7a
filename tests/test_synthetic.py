"""Synthetic scenes: determinism, label content, depth/mesh/pose consistency, street depth modes."""

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from conftest import REPO
from panrecon_jax.config import load_config
from panrecon_jax.data import camera, raycast
from panrecon_jax.data import primitives as prim
from panrecon_jax.data import materials, synthetic, synthetic_room, synthetic_street
from panrecon_jax.data.classes import ClassRegistry

ROOM_FRAMES, H, W = 12, 60, 80


def _config(source="synthetic_room", **synthetic_overrides):
    name = "synthetic_street.py" if source == "synthetic_street" else "smoke.py"
    over = {"data.synthetic.num_frames": ROOM_FRAMES, "data.synthetic.height": H,
            "data.synthetic.width": W, "data.synthetic.sensor": "clean"}  # exact (test_sensor.py)
    over.update({f"data.synthetic.{k}": v for k, v in synthetic_overrides.items()})
    return load_config(str(REPO / "configs" / name), over)


@pytest.fixture(scope="module")
def room():
    return synthetic.make_synthetic_scene(_config())


def mesh_distance(mesh: trimesh.Trimesh, points: np.ndarray, k: int = 32):
    """Exact (distance [M], nearest face [M]) from points to the mesh.

    The k faces with the nearest centroids are searched first; where a face outside them
    could still be closer (centroid distance minus the largest centroid-vertex radius), all
    faces within reach are searched."""
    tri = mesh.triangles
    centers = tri.mean(axis=1)
    reach = np.linalg.norm(tri - centers[:, None], axis=-1).max()
    tree = cKDTree(centers)
    cdist, faces = tree.query(points, k=k)

    def closest(pts, cand):
        rep = np.repeat(pts, cand.shape[1], axis=0)
        cp = trimesh.triangles.closest_point(tri[cand.reshape(-1)], rep)
        d = np.linalg.norm(cp - rep, axis=1).reshape(cand.shape)
        best = d.argmin(1)
        return d[np.arange(len(pts)), best], cand[np.arange(len(pts)), best]

    dist, face = closest(points, faces)
    for i in np.flatnonzero(dist > cdist[:, -1] - reach):
        cand = np.asarray(tree.query_ball_point(points[i], dist[i] + reach))[None]
        dist[i], face[i] = (a[0] for a in closest(points[i:i + 1], cand))
    return dist, face


def sample_pixels(scene, frames, per_frame, seed=0):
    """World points, (frame, v, u) of random valid-depth pixels."""
    rng = np.random.default_rng(seed)
    pts, where = [], []
    for i in frames:
        v, u = np.nonzero(scene.depth[i] > 0)
        pick = rng.choice(len(v), size=min(per_frame, len(v)), replace=False)
        v, u = v[pick], u[pick]
        d = scene.depth[i][v, u].astype(np.float64)
        pc = camera.camera_dirs(scene.K[i], np.stack([u, v], -1).astype(np.float64)) * d[:, None]
        pts.append(pc @ scene.c2w[i, :3, :3].T + scene.c2w[i, :3, 3])
        where.append(np.stack([np.full_like(v, i), v, u], -1))
    return np.concatenate(pts), np.concatenate(where)


# ---- room --------------------------------------------------------------------------------
def test_room_is_deterministic_from_seed(room):
    again = synthetic.make_synthetic_scene(_config())
    for key in ("rgb", "depth", "semantic", "instance", "c2w"):
        np.testing.assert_array_equal(getattr(room, key), getattr(again, key), err_msg=key)
    np.testing.assert_array_equal(room.gt_mesh.vertices, again.gt_mesh.vertices)
    other = synthetic_room.make_room(_config().data.synthetic, seed=1)
    assert not np.array_equal(room.rgb, other.rgb)
    assert not np.allclose(room.c2w, other.c2w)
    for key in ("rgb", "depth", "instance", "c2w"):
        np.testing.assert_array_equal(getattr(room.offpath, key), getattr(again.offpath, key))


def test_frames_rendered_on_threads_equal_one_frame_at_a_time(monkeypatch):
    from panrecon_jax.data import primitives as prim
    from panrecon_jax.streaming import threaded_map

    used = []
    monkeypatch.setattr(raycast, "threaded_map",  # two threads even on a one-core runner
                        lambda fn, n: used.append(n) or threaded_map(fn, n, workers=2))
    parts = prim.PartSet.pack([
        prim.Part(kind=prim.QUAD, center=(0.0, 0.0, 0.0), size=(1.5, 1.5, 0.0), semantic=1,
                  instance=0),
        prim.Part(kind=prim.BOX, center=(0.2, 0.0, 0.3), size=(0.3, 0.2, 0.3), semantic=2,
                  instance=1)])
    K = raycast.intrinsics_from_fov(48, 64, 70.0)
    c2w = np.stack([raycast.look_at((2.0 * np.cos(a), 2.0 * np.sin(a), 1.2), (0, 0, 0.2))
                    for a in np.linspace(0.0, 2.0, 5)])
    frames = raycast.render_frames(parts, K, c2w, 48, 64)
    assert used == [5]
    assert len({frames["rgb"][i].tobytes() for i in range(5)}) == 5  # five different views
    for i in range(len(c2w)):
        one = raycast.render_frame(parts, K, c2w[i], 48, 64)
        assert (one.semantic == 2).any()  # the box is in view
        for key in ("rgb", "depth", "semantic", "instance"):
            np.testing.assert_array_equal(frames[key][i], getattr(one, key), err_msg=key)


def test_room_class_list_matches_the_config():
    config_names = ClassRegistry.from_specs(load_config(str(REPO / "configs/base.py"))
                                            .data.classes).names
    assert ClassRegistry.from_specs(synthetic_room.ROOM_CLASSES).names == config_names


def test_room_has_enough_thing_classes_and_instances(room):
    mesh = room.gt_mesh
    sem, inst = mesh.vertex_attributes["semantic"], mesh.vertex_attributes["instance"]
    thing = room.classes.thing_mask()
    ids = np.unique(inst[inst > 0])
    assert len(ids) >= synthetic_room.MIN_INSTANCES
    assert np.array_equal(ids, np.arange(1, len(ids) + 1))  # global ids 1..N
    assert len(np.unique(sem[inst > 0])) >= synthetic_room.MIN_THING_CLASSES
    assert thing[sem[inst > 0]].all() and not thing[sem[inst == 0]].any()
    # each instance has one class, in the mesh and in every rendered frame
    per_inst = {int(i): np.unique(sem[inst == i]) for i in ids}
    assert all(len(v) == 1 for v in per_inst.values())
    seen = room.instance > 0
    assert np.array_equal(room.semantic[seen], np.array([per_inst[int(i)][0]
                                                         for i in room.instance[seen]]))
    assert not thing[room.semantic[~seen]].any()
    assert room.semantic.dtype == np.uint16 and room.instance.dtype == np.uint16


def test_room_frames_have_valid_depth_and_eye_height_cameras(room):
    assert (room.depth > 0).mean(axis=(1, 2)).min() > 0.95
    heights = room.c2w[:, 2, 3]
    assert heights.min() >= 1.3 and heights.max() <= 1.7
    parts = prim.PartSet.pack(synthetic_room.room_parts(room.classes,
                                                        np.random.default_rng(0)))
    assert prim.surface_distance(parts, room.c2w[:, :3, 3]).min() > 0.2


def test_depth_backprojects_onto_gt_mesh_within_1mm(room):
    pts, _ = sample_pixels(room, range(room.num_frames), 150)
    dist, _ = mesh_distance(room.gt_mesh, pts)
    assert dist.max() < 1e-3, f"{(dist >= 1e-3).sum()} points off the mesh, max {dist.max()}"


def test_gt_mesh_labels_match_rendered_labels(room):
    pts, where = sample_pixels(room, range(room.num_frames), 150, seed=1)
    _, face = mesh_distance(room.gt_mesh, pts)
    vert = room.gt_mesh.faces[face, 0]
    f, v, u = where.T
    for key in ("semantic", "instance"):
        agree = room.gt_mesh.vertex_attributes[key][vert] == getattr(room, key)[f, v, u]
        assert agree.mean() > 0.99, key


def test_pose_convention_by_reprojection_into_the_next_frame(room):
    agree, n_seen, n_inside = [], 0, 0
    for i in range(room.num_frames - 1):
        pts, where = sample_pixels(room, [i], 400, seed=i)
        uv, z = camera.project(pts, room.K[i + 1], room.c2w[i + 1])
        n_inside += ((z > 0) & (uv >= -0.5).all(1) & (uv[:, 0] < W - 0.5)
                     & (uv[:, 1] < H - 0.5)).sum()
        # seen in frame i + 1: inside, in front, depth within 5 cm of that frame's depth
        seen, pix = camera.visible(pts, room.K[i + 1], room.c2w[i + 1], room.depth[i + 1],
                                   tol=0.05)
        n_seen += seen.sum()
        _, v, u = where[seen].T
        for key in ("semantic", "instance"):
            label = getattr(room, key)
            agree.append(label[i + 1].reshape(-1)[pix[seen]] == label[i][v, u])
    assert n_inside > 500 and n_seen > 0.5 * n_inside  # the rest: occluded in frame i + 1
    assert np.concatenate(agree).mean() > 0.97
    # the same check with an OpenGL-style pose (y and z flipped) must fail
    flip = room.c2w[1] @ np.diag([1.0, -1.0, -1.0, 1.0])
    pts, _ = sample_pixels(room, [0], 400)
    assert camera.visible(pts, room.K[1], flip, room.depth[1], tol=0.05)[0].mean() < 0.1


def test_same_class_instances_touch(room):
    mesh = room.gt_mesh
    sem, inst = mesh.vertex_attributes["semantic"], mesh.vertex_attributes["instance"]
    touching = []
    for name in ("chair", "cabinet", "box"):
        ids = np.unique(inst[sem == room.classes.id_of(name)])
        gaps = [cKDTree(mesh.vertices[inst == a]).query(mesh.vertices[inst == b])[0].min()
                for a in ids for b in ids if a < b]
        if gaps and min(gaps) < 0.03:
            touching.append(name)
    assert touching, "no two instances of one class within 3 cm"


def test_objects_are_partly_hidden(room):
    parts = synthetic_room.room_parts(room.classes, np.random.default_rng(0))
    ids = np.unique([p.instance for p in parts if p.instance])
    K = room.K[0]
    occluded = 0
    for k in ids:
        alone = prim.PartSet.pack([p for p in parts if p.instance == k])
        for i in range(0, room.num_frames, 3):
            solo = raycast.cast(alone, K, room.c2w[i], H, W)[1] >= 0
            if solo.sum() > 30 and (room.instance[i][solo] == k).mean() < 0.7:
                occluded += 1
                break
    assert occluded >= 3  # several objects are partly hidden behind others in some view


def _layout(seed):
    classes = ClassRegistry.from_specs(synthetic_room.ROOM_CLASSES)
    return synthetic_room.room_layout(classes, np.random.default_rng(seed)), classes


def _things(layout, classes):
    """{instance id: (class name, parts)} of a layout's thing instances."""
    out = {}
    for p in layout.parts:
        if p.instance:
            out.setdefault(p.instance, (classes.names[p.semantic - 1], []))[1].append(p)
    return out


def test_room_layout_varies_with_the_seed():
    sizes, class_sets, counts = [], set(), set()
    for seed in range(10):
        layout, classes = _layout(seed)
        things = _things(layout, classes)
        names = frozenset(name for name, _ in things.values())
        for (lo, hi), v in zip(synthetic_room.ROOM_RANGES, layout.size):
            assert lo <= v <= hi
        assert len(names) >= synthetic_room.MIN_THING_CLASSES
        assert len(things) >= synthetic_room.MIN_INSTANCES
        sizes.append(layout.size)
        class_sets.add(names)
        counts.add(tuple(sorted((n, sum(v[0] == n for v in things.values())) for n in names)))
    assert len({tuple(np.round(s, 2)) for s in sizes}) == 10
    assert len(class_sets) >= 3 and len(counts) >= 8


def test_room_keeps_its_hard_cases_in_most_seeds():
    touching, hidden, thin = 0, 0, 0
    for seed in range(10):
        layout, classes = _layout(seed)
        parts = prim.PartSet.pack(layout.parts)
        lo, hi = parts.aabb()
        sem = np.array([classes.names[s - 1] if s else "" for s in parts.semantic])
        inst = parts.instance
        found = False
        for name in ("cabinet", "box", "chair"):
            ids = np.unique(inst[sem == name])
            for a in ids:
                for b in ids[ids > a]:
                    # gap between the two instances' part boxes (max over axes, min over pairs)
                    gap = np.maximum(lo[inst == b][None] - hi[inst == a][:, None],
                                     lo[inst == a][:, None] - hi[inst == b][None]).max(-1)
                    found |= bool(gap.min() < 0.03)
        touching += found
        tables = np.flatnonzero((sem == "table") & (parts.kind == prim.BOX)
                                & (parts.size[:, 2] < 0.03))  # table tops
        boxes = np.flatnonzero(sem == "box")
        hidden += any((lo[b, :2] >= lo[t, :2]).all() and (hi[b, :2] <= hi[t, :2]).all()
                      and hi[b, 2] < lo[t, 2] for t in tables for b in boxes)
        thin += bool(((parts.kind == prim.CYLINDER) & (parts.size[:, 0] < 0.02)
                      & (parts.instance > 0)).any())
    assert touching >= 9 and hidden >= 5 and thin == 10


def test_every_seed_generates_with_every_thing_seen_twice_and_revisited():
    cfg = _config(num_frames=32, offpath_frames=2).data.synthetic
    cfg.height, cfg.width = 30, 40
    for seed in range(10):
        scene = synthetic_room.make_room(cfg, seed=seed)  # raises if a camera is too close
        inst = scene.gt_mesh.vertex_attributes["instance"]
        ids = np.unique(inst[inst > 0])
        counts = np.stack([(scene.instance == k).sum(axis=(1, 2)) for k in ids])
        assert ((counts > 0).sum(1) >= 2).all(), f"seed {seed}: a thing is seen in < 2 frames"
        # seen (>= 5 px) in two frames at least a quarter of the trajectory apart
        revisited = [(c >= 5).any() and np.ptp(np.flatnonzero(c >= 5)) >= 8 for c in counts]
        assert np.mean(revisited) >= 0.8, f"seed {seed}: {np.mean(revisited):.2f} revisited"


def room_layout_path_xy(seed=0, samples=2000):
    """[samples, 2] plan positions along the training loop of seed's room."""
    layout, _ = _layout(seed)
    return layout.path.at(np.linspace(0.0, 1.0, samples))[0][:, :2]


def test_offpath_views_are_held_out_views_off_the_path(room):
    off = room.offpath
    n = _config().data.synthetic.offpath_frames
    assert n > 0 and off.num_frames == n
    assert off.names == [f"offpath-{i:06d}" for i in range(n)]
    np.testing.assert_array_equal(off.K, np.broadcast_to(room.K[0], off.K.shape))
    assert off.rgb.shape[1:] == room.rgb.shape[1:] and off.instance.shape[1:] == (H, W)
    assert off.classes.names == room.classes.names
    eye, train = off.c2w[:, :3, 3], room.c2w[:, :3, 3]
    heading = lambda c2w: c2w[:, :3, 2]  # noqa: E731  (camera z = viewing direction)
    dist = np.linalg.norm(eye[:, None] - train[None], axis=-1)
    angle = np.degrees(np.arccos(np.clip(heading(off.c2w) @ heading(room.c2w).T, -1, 1)))
    assert ((dist > 0.1) | (angle > 10)).all()
    # places the loop does not pass: in plan, >= 0.4 m from the path (seed 0's room allows it)
    path = room_layout_path_xy()
    assert np.linalg.norm(eye[:, None, :2] - path[None], axis=-1).min() >= 0.4
    assert np.isin(np.round(eye[:, 2], 6), synthetic_room.OFFPATH_HEIGHTS).all()
    parts = prim.PartSet.pack(synthetic_room.room_parts(room.classes, np.random.default_rng(0)))
    assert not parts.inside_aabbs(eye, margin=synthetic_room.CAMERA_CLEARANCE_M).any()
    assert (off.depth > 0).mean() > 0.95
    assert ((off.instance > 0).mean(axis=(1, 2)) > 0.01).mean() >= 0.75  # they look at things


def test_offpath_frames_zero_means_none():
    cfg = _config(num_frames=2, offpath_frames=0).data.synthetic
    cfg.height, cfg.width = 12, 16
    assert synthetic_room.make_room(cfg, seed=0).offpath is None
    cfg.offpath_frames = -1
    with pytest.raises(ValueError, match="offpath_frames"):
        synthetic_room.make_room(cfg, seed=0)


# ---- materials ---------------------------------------------------------------------------
def test_instances_of_one_class_differ_and_classes_have_several_families():
    chair_textures = set()
    differ = 0
    for seed in range(10):
        layout, classes = _layout(seed)
        looks = {}
        for name, parts in _things(layout, classes).values():
            looks.setdefault(name, []).append(np.asarray(parts[0].color_a))
            if name == "chair":
                chair_textures.add(parts[0].texture)  # the seat: wood, fabric or plastic
        differ += any(np.abs(a - b).max() > 0.05 for v in looks.values()
                      for i, a in enumerate(v) for b in v[i + 1:])
    assert differ == 10  # in every room some class has instances that look different
    assert len(chair_textures) >= 2  # chairs come in more than one material family


def test_matching_sets_look_alike_but_not_identical():
    rng = np.random.default_rng(0)
    base = materials.for_class(rng, "chair")
    twin = materials.variant(rng, base)
    assert twin.texture == base.texture
    assert 0 < np.abs(np.subtract(twin.color_a, base.color_a)).max() < 0.1
    with pytest.raises(ValueError, match="spaceship"):
        materials.for_class(rng, "spaceship")


def test_unknown_source_is_an_error_naming_it():
    config = _config()
    config.data.source = "scannet"
    with pytest.raises(ValueError, match="scannet"):
        synthetic.make_synthetic_scene(config)


# ---- street ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def street():
    return synthetic.make_synthetic_scene(_config("synthetic_street", num_frames=10,
                                                  street_depth="dense"))


def test_street_class_list_matches_the_config():
    config = load_config(str(REPO / "configs/synthetic_street.py"))
    assert (ClassRegistry.from_specs(synthetic_street.STREET_CLASSES).names
            == ClassRegistry.from_specs(config.data.classes).names)


def test_street_content_and_drive(street):
    mesh = street.gt_mesh
    sem, inst = mesh.vertex_attributes["semantic"], mesh.vertex_attributes["instance"]
    assert street.outdoor
    assert len(np.unique(inst[inst > 0])) >= 25
    things = [street.classes.id_of(n) for n in ("car", "pole", "person", "bicycle")]
    assert set(things) <= set(np.unique(sem[inst > 0]).tolist())
    assert set(range(1, 5)) <= set(np.unique(street.semantic).tolist())  # all stuff is seen
    assert len(np.unique(street.instance)) - 1 >= 15
    eye = street.c2w[:, :3, 3]
    assert 0.9 * 100.0 <= np.ptp(eye[:, 0]) <= 1.1 * 100.0  # the drive's length is jittered
    assert np.abs(eye[:, 2] - 1.6).max() <= 0.1 + 1e-9
    d = street.depth[street.depth > 0]
    assert d.max() <= synthetic_street.MAX_DEPTH_M and (street.depth > 0).mean() > 0.6


def test_street_depth_backprojects_onto_gt_mesh_within_1mm(street):
    pts, where = sample_pixels(street, range(street.num_frames), 150, seed=2)
    dist, face = mesh_distance(street.gt_mesh, pts)
    assert dist.max() < 1e-3, f"{(dist >= 1e-3).sum()} points off the mesh, max {dist.max()}"
    f, v, u = where.T
    vert = street.gt_mesh.faces[face, 0]
    assert (street.gt_mesh.vertex_attributes["instance"][vert] == street.instance[f, v, u]
            ).mean() > 0.99


def test_street_same_class_instances_close(street):
    mesh = street.gt_mesh
    sem, inst = mesh.vertex_attributes["semantic"], mesh.vertex_attributes["instance"]
    for name, gap in (("car", 1.0), ("bicycle", 0.2), ("person", 0.05)):
        ids = np.unique(inst[sem == street.classes.id_of(name)])
        trees = {a: cKDTree(mesh.vertices[inst == a]) for a in ids}
        best = min(trees[a].query(mesh.vertices[inst == b])[0].min()
                   for a in ids for b in ids if a < b)
        assert best < gap, f"no two {name} instances within {gap} m ({best:.2f} m)"


def test_lidar_depth_is_a_sparse_subset_of_dense_depth(street):
    lidar = synthetic.make_synthetic_scene(_config("synthetic_street", num_frames=10,
                                                   street_depth="lidar"))
    valid = lidar.depth > 0
    np.testing.assert_array_equal(lidar.depth[valid], street.depth[valid])
    np.testing.assert_array_equal(lidar.semantic, street.semantic)
    # at 80 x 60 a pixel spans ~1 deg, wider than the beam spacing, so the ring band is dense
    assert valid.mean() < 0.6 * (street.depth > 0).mean()
    # at the default 320 x 240, 80 deg: 5-10% of pixels carry a return, in ring-like rows
    K = raycast.intrinsics_from_fov(240, 320, 80.0)
    mask = raycast.lidar_mask(K, lidar.c2w[0], 240, 320,
                              elevations_deg=synthetic_street.LIDAR_ELEVATIONS_DEG,
                              azimuth_step_deg=synthetic_street.LIDAR_AZIMUTH_STEP_DEG)
    assert 0.05 <= mask.mean() <= 0.10
    assert not mask[:90].any()  # nothing far above the horizon (top ring is +2 deg)


def test_street_varies_with_the_seed_and_never_comes_too_close():
    classes = ClassRegistry.from_specs(synthetic_street.STREET_CLASSES)
    counts, lengths, heights = set(), set(), set()
    for seed in range(10):
        rng = np.random.default_rng(seed)
        style = synthetic_street.street_style(rng, 100.0)
        parts = prim.PartSet.pack(synthetic_street.street_parts(classes, rng, style))
        c2w = synthetic_street.street_trajectory(20, style, rng)
        off = synthetic_street.offpath_poses(6, style, parts, rng)
        for poses in (c2w, off):
            assert not parts.inside_aabbs(poses[:, :3, 3],
                                          margin=synthetic_street.CAMERA_CLEARANCE_M).any()
        thing = parts.instance > 0
        counts.add(tuple(len(np.unique(parts.instance[thing & (parts.semantic == c)]))
                         for c in range(5, 9)))
        lengths.add(round(style.length, 3))
        building = parts.semantic == classes.id_of("building")
        heights.add(round(float(parts.size[building, 2].max()), 3))
    assert len(counts) == 10 and len(lengths) == 10 and len(heights) == 10


def test_street_offpath_views_stand_on_the_sidewalk_or_the_other_lane(street):
    off = street.offpath
    assert off.num_frames == _config("synthetic_street").data.synthetic.offpath_frames > 0
    assert off.names[0] == "offpath-000000" and off.outdoor
    eye = off.c2w[:, :3, 3]
    on_walk = (np.abs(eye[:, 1]) >= 5.0) & (eye[:, 2] >= 1.3)
    other_lane = np.abs(eye[:, 1] + synthetic_street.LANE_Y) <= 0.3
    assert (on_walk | other_lane).all() and on_walk.any() and other_lane.any()
    assert np.linalg.norm(eye[:, None] - street.c2w[None, :, :3, 3], axis=-1).min() > 2.0
    assert (off.depth > 0).mean() > 0.5 and len(np.unique(off.instance)) > 5


def test_bad_street_depth_mode_is_an_error_naming_the_field():
    with pytest.raises(ValueError, match="street_depth"):
        synthetic.make_synthetic_scene(_config("synthetic_street", num_frames=2,
                                               street_depth="radar"))


def test_room_scene_bounds_are_the_room(room):
    norm = room.normalization(trim=0.0)
    size = synthetic_room.room_layout(room.classes, np.random.default_rng(0)).size
    np.testing.assert_allclose(norm.bounds_min, [0, 0, 0], atol=0.05)
    np.testing.assert_allclose(norm.bounds_max, size, atol=0.05)


def test_make_scene_script_writes_a_loadable_scene(tmp_path):
    from panrecon_jax.data.sevenscenes import load_sevenscenes

    out = tmp_path / "room"
    cmd = [sys.executable, str(REPO / "experiments/make_scene.py"),
           f"--config={REPO / 'configs/smoke.py'}", f"--out={out}",
           "--config.data.synthetic.num_frames=3", "--config.data.synthetic.height=24",
           "--config.data.synthetic.width=32", "--config.data.synthetic.mesh_subdivisions=0",
           "--config.data.synthetic.sensor=clean"]
    subprocess.run(cmd, check=True, capture_output=True, cwd=REPO, timeout=120)
    assert (out / "preview.png").is_file() and (out / "gt_mesh.ply").is_file()
    back = load_sevenscenes(out, classes=ClassRegistry.from_specs(synthetic_room.ROOM_CLASSES))
    made = synthetic_room.make_room(load_config(str(REPO / "configs/smoke.py"), {
        "data.synthetic.num_frames": 3, "data.synthetic.height": 24,
        "data.synthetic.width": 32, "data.synthetic.mesh_subdivisions": 0}).data.synthetic,
        seed=0)
    np.testing.assert_array_equal(np.asarray(back.instance[:]), made.instance)
    np.testing.assert_allclose(np.asarray(back.depth[:]), made.depth, atol=6e-4)
    np.testing.assert_allclose(back.c2w, made.c2w, atol=1e-12)
