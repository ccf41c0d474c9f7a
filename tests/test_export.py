"""Exports: labelled PLY/GLB, point clouds, classes.json, renders, smooth paths, report."""

import json
import re
import threading

import numpy as np
import plyfile
import pytest
import trimesh
from hypothesis import given, strategies as st
from scipy.spatial.transform import Rotation

from panrecon_jax.data.camera import up_from_cameras
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import figures, meshes, palettes, renders, report
from panrecon_jax.workdir import read_image, read_json

CLASSES = ClassRegistry.from_specs([
    "wall|wall|stuff", "floor|floor|stuff", "ceiling|ceiling|stuff",
    "chair|chair|thing", "table|table|thing"])


def labelled_box():
    """A subdivided box with every vertex labelled: floor stuff, two chairs, one table."""
    mesh = trimesh.creation.box(extents=(2.0, 3.0, 1.0)).subdivide().subdivide()
    v = np.asarray(mesh.vertices)
    semantic = np.where(v[:, 2] < -0.49, 2, np.where(v[:, 0] < 0, 4, 5))
    instance = np.where(semantic == 4, 1 + (v[:, 1] > 0), np.where(semantic == 5, 7, 0))
    return v + [10.0, -5.0, 2.0], np.asarray(mesh.faces), semantic, instance


def test_panoptic_ply_header_has_exactly_the_properties_and_types(tmp_path):
    v, f, sem, ins = labelled_box()
    path = meshes.write_panoptic_mesh(tmp_path / "export" / "panoptic_mesh.ply", v, f, sem,
                                      ins, CLASSES)
    ply = plyfile.PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    props = [(p.name, p.val_dtype) for p in ply["vertex"].properties]
    assert props == [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                     ("blue", "u1"), ("semantic", "i4"), ("instance", "i4"),
                     ("panoptic", "i4")]
    (face_prop,) = ply["face"].properties
    assert (face_prop.name, face_prop.len_dtype, face_prop.val_dtype) == \
        ("vertex_indices", "u1", "i4")
    assert ply["vertex"].count == len(v) and ply["face"].count == len(f)
    assert not list(tmp_path.glob("export/.*")), "temporary file left behind"


def test_panoptic_ply_values_round_trip(tmp_path):
    v, f, sem, ins = labelled_box()
    rgb = np.random.default_rng(0).integers(0, 256, (len(v), 3), dtype=np.uint8)
    path = meshes.write_panoptic_mesh(tmp_path / "m.ply", v, f, sem, ins, CLASSES, rgb=rgb)
    back = meshes.read_labelled_ply(path)
    np.testing.assert_allclose(back["vertices"], v, rtol=1e-6)  # float32 storage
    np.testing.assert_array_equal(back["faces"], f)
    np.testing.assert_array_equal(back["rgb"], rgb)
    np.testing.assert_array_equal(back["semantic"], sem)
    np.testing.assert_array_equal(back["instance"], ins)
    np.testing.assert_array_equal(back["panoptic"], sem * 1000 + ins)
    assert set(np.unique(back["panoptic"])) == {2000, 4001, 4002, 5007}


def test_stuff_instances_are_written_as_zero_and_bad_ids_fail(tmp_path):
    v, f, sem, ins = labelled_box()
    noisy = np.where(sem == 2, 9, ins)  # an instance id on floor (stuff) vertices
    back = meshes.read_labelled_ply(
        meshes.write_panoptic_mesh(tmp_path / "m.ply", v, f, sem, noisy, CLASSES))
    assert (back["instance"][sem == 2] == 0).all()
    with pytest.raises(ValueError, match="semantic ids must be in 0..5"):
        meshes.write_panoptic_mesh(tmp_path / "bad.ply", v, f, sem + 3, ins, CLASSES)
    with pytest.raises(ValueError, match="instance ids must be in 0..999"):
        meshes.write_panoptic_mesh(tmp_path / "bad.ply", v, f, sem, ins + 1000, CLASSES)
    with pytest.raises(ValueError, match=r"face indices must be in 0\.\."):
        meshes.write_panoptic_mesh(tmp_path / "bad.ply", v, f + len(v), sem, ins, CLASSES)
    assert not (tmp_path / "bad.ply").exists()


def test_mesh_views_are_coloured_by_rgb_class_and_instance(tmp_path):
    v, f, sem, ins = labelled_box()
    rgb = np.full((len(v), 3), 77, np.uint8)
    paths = meshes.write_mesh_views(tmp_path, v, f, sem, ins, CLASSES, rgb=rgb)
    assert sorted(p.name for p in paths.values()) == \
        ["mesh_instance.ply", "mesh_rgb.ply", "mesh_semantic.ply"]
    sem_mesh = trimesh.load(paths["semantic"], process=False)
    np.testing.assert_array_equal(sem_mesh.visual.vertex_colors[:, :3], CLASSES.colors()[sem])
    inst = meshes.read_labelled_ply(paths["instance"])["rgb"]
    chair_a, chair_b = inst[ins == 1][0], inst[ins == 2][0]
    assert (inst[ins == 1] == chair_a).all() and not np.array_equal(chair_a, chair_b)
    assert (inst[ins == 0] == 0).all()
    np.testing.assert_array_equal(meshes.read_labelled_ply(paths["rgb"])["rgb"], rgb)


def test_glb_loads_back_with_vertex_colours_and_upright_node(tmp_path):
    v, f, sem, ins = labelled_box()
    colors = palettes.panoptic_colors(sem, ins, CLASSES)
    path = meshes.write_glb(tmp_path / "panoptic.glb", v, f, colors, up=(0.0, 0.0, 1.0))
    assert path.read_bytes()[:4] == b"glTF"
    scene = trimesh.load(path)
    (geom,) = scene.geometry.values()
    assert geom.visual.kind == "vertex"
    np.testing.assert_allclose(geom.vertices, v, atol=1e-5)  # buffer stays in world frame
    np.testing.assert_array_equal(geom.visual.vertex_colors[:, :3], colors)
    dumped = scene.to_geometry()
    np.testing.assert_allclose(dumped.vertices[:, 1], v[:, 2], atol=1e-5)  # world z -> +Y


def test_pointcloud_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3)) * 5
    colors = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    sem = rng.integers(0, 6, 500)
    ins = np.where(sem >= 4, rng.integers(1, 30, 500), 0)
    path = meshes.write_pointcloud(tmp_path / "pointcloud.ply", pts, colors, sem, ins, CLASSES)
    ply = plyfile.PlyData.read(str(path))
    assert [e.name for e in ply.elements] == ["vertex"]
    back = meshes.read_labelled_ply(path)
    assert "faces" not in back
    np.testing.assert_allclose(back["vertices"], pts, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(back["rgb"], colors)
    np.testing.assert_array_equal(back["panoptic"], sem * 1000 + ins)


def test_classes_json_content_and_round_trip(tmp_path):
    path = meshes.write_classes_json(tmp_path / "classes.json", CLASSES)
    data = read_json(path)
    assert data["panoptic"] == "semantic * 1000 + instance"
    items = data["classes"]
    assert [d["id"] for d in items] == list(range(6))
    assert items[0]["name"] == "void" and items[0]["color"] == [0, 0, 0]
    assert [(d["name"], d["kind"]) for d in items[1:]] == [
        ("wall", "stuff"), ("floor", "stuff"), ("ceiling", "stuff"), ("chair", "thing"),
        ("table", "thing")]
    assert [d["color"] for d in items] == CLASSES.colors().tolist()
    assert ClassRegistry.from_json(items[1:]) == CLASSES


def test_panoptic_colours_tint_things_and_keep_stuff_in_class_colour():
    sem = np.array([0, 1, 4, 4, 4])
    ins = np.array([0, 5, 0, 1, 2])
    col = palettes.panoptic_colors(sem, ins, CLASSES).astype(int)
    cls = CLASSES.colors().astype(int)
    assert (col[0] == 0).all()
    np.testing.assert_array_equal(col[1], cls[1])  # stuff ignores its instance id
    np.testing.assert_array_equal(col[2], cls[4])  # thing without instance: class colour
    assert not np.array_equal(col[3], col[4])
    expected = np.round(0.65 * palettes.instance_colors(np.array([1]))[0] + 0.35 * cls[4])
    np.testing.assert_array_equal(col[3], expected)


def test_depth_colour_map_blacks_out_invalid_depth():
    depth = np.array([[0.0, 1.0, 2.0], [np.nan, 3.0, -1.0]])
    rgb = palettes.depth_colors(depth, depth_range=(1.0, 3.0))
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    invalid = np.array([[True, False, False], [True, False, True]])
    assert (rgb[invalid] == 0).all() and (rgb[~invalid].max(1) > 0).all()
    assert not np.array_equal(rgb[0, 1], rgb[1, 1])


def random_poses(rng, n):
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    out[:, :3, 3] = rng.normal(size=(n, 3))
    return out


@given(seed=st.integers(0, 2**31 - 1))
def test_smooth_path_is_rigid_and_passes_through_key_poses(seed):
    rng = np.random.default_rng(seed)
    keys = random_poses(rng, 5)
    path = renders.smooth_path(keys, 4 * 4 + 1)
    assert path.shape == (17, 4, 4)
    rot = path[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    np.testing.assert_array_equal(path[:, 3], np.broadcast_to([0, 0, 0, 1.0], (17, 4)))
    np.testing.assert_allclose(path[::4], keys, atol=1e-9)


def test_smooth_path_is_smooth_between_keys():
    rng = np.random.default_rng(3)
    keys = random_poses(rng, 4)
    path = renders.smooth_path(keys, 301)
    pos = path[:, :3, 3]
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    jump = np.linalg.norm(np.diff(pos, 2, axis=0), axis=1)
    assert jump.max() < 0.05 * step.max()  # no kinks: second differences stay small
    angles = Rotation.from_matrix(path[1:, :3, :3] @ path[:-1, :3, :3].transpose(0, 2, 1))
    assert angles.magnitude().max() < 0.1  # radians per step: no flips


def test_smooth_path_edge_cases():
    key = random_poses(np.random.default_rng(0), 1)
    np.testing.assert_allclose(renders.smooth_path(key, 3), np.repeat(key, 3, 0), atol=1e-12)
    with pytest.raises(ValueError, match="last row"):
        renders.smooth_path(key * 2, 3)
    with pytest.raises(ValueError, match="not finite"):
        renders.smooth_path(np.full((2, 4, 4), np.nan), 3)


def _fake_images(c2w, height, width):
    yy, xx = np.mgrid[:height, :width]
    sem = (xx * 6 // width).astype(np.int32)
    ins = np.where(sem >= 4, 1 + yy * 3 // height, 0).astype(np.int32)
    depth = 0.5 + xx / width * 3.0 + c2w[0, 3]
    depth[0, 0] = 0.0
    rgb = np.stack([xx / width, yy / height, np.full(xx.shape, 0.25)], -1)
    return {"rgb": rgb, "depth": depth, "semantic": sem, "instance": ins}


def fake_render_fn(calls, first_waits_for=None):
    """A render fn that records its calls. first_waits_for (first pose, event, last pose):
    the first pose's render waits until the last pose's has set the event, so with renders
    running at once the first finishes last."""
    def render(K, c2w, height, width):
        first, event, last = first_waits_for or (None, None, None)
        if first is not None and np.allclose(c2w, first):
            event.wait(timeout=10.0)
        calls.append((np.array(K), np.array(c2w), height, width))
        if last is not None and np.allclose(c2w, last):
            event.set()
        return _fake_images(c2w, height, width)
    return render


def test_renders_written_with_sizes_and_dtypes(tmp_path):
    calls = []
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    keys = random_poses(np.random.default_rng(2), 3)
    waits = (keys[0], threading.Event(), keys[2])
    out = renders.write_renders(tmp_path / "renders", fake_render_fn(calls, waits), K, keys,
                                24, 32, CLASSES, names=["a", "b", "c"])
    assert list(out) == ["a", "b", "c"] and len(calls) == 3
    np.testing.assert_allclose(calls[-1][1], keys[0])  # two at a time: view a finished last
    for name, pose in zip("abc", keys):  # and each view's files are its own pose's render
        expected = fake_render_fn([])(K, pose, 24, 32)["depth"]
        np.testing.assert_array_equal(read_image(out[name]["depth_mm"], unchanged=True),
                                      np.where(expected > 0, np.round(expected * 1000), 0))
    files = sorted(p.name for p in (tmp_path / "renders").iterdir())
    assert len(files) == 27 and all(not f.startswith(".") for f in files)
    for kind in ("rgb", "depth", "semantic", "instance", "panoptic"):
        image = read_image(out["b"][kind], unchanged=True)
        assert image.shape == (24, 32, 3) and image.dtype == np.uint8, kind
    sem = read_image(out["b"]["semantic_id"], unchanged=True)
    ins = read_image(out["b"]["instance_id"], unchanged=True)
    pan = read_image(out["b"]["panoptic_id"], unchanged=True)
    depth = read_image(out["b"]["depth_mm"], unchanged=True)
    for image in (sem, ins, pan, depth):
        assert image.shape == (24, 32) and image.dtype == np.uint16
    expected = fake_render_fn([])(K, keys[1], 24, 32)
    np.testing.assert_array_equal(sem, expected["semantic"])
    np.testing.assert_array_equal(pan, expected["semantic"] * 1000 + expected["instance"])
    np.testing.assert_array_equal(depth, np.where(expected["depth"] > 0,
                                                  np.round(expected["depth"] * 1000), 0))
    rgb = read_image(out["b"]["rgb"])
    np.testing.assert_array_equal(rgb, np.round(expected["rgb"] * 255).astype(np.uint8))
    assert (read_image(out["b"]["depth"])[0, 0] == 0).all()  # invalid depth is black


def test_path_renders_and_bad_render_output(tmp_path):
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    keys = random_poses(np.random.default_rng(4), 2)
    calls = []
    out = renders.write_path_renders(tmp_path, fake_render_fn(calls), K, keys, 5, 12, 16,
                                     CLASSES)
    assert list(out) == [f"path_{i:03d}" for i in range(5)] and len(calls) == 5
    expected = fake_render_fn([])(K, keys[-1], 12, 16)["depth"]  # the path ends at the last key
    np.testing.assert_array_equal(read_image(out["path_004"]["depth_mm"], unchanged=True),
                                  np.where(expected > 0, np.round(expected * 1000), 0))

    def broken(K, c2w, height, width):
        return {"rgb": np.zeros((height, width, 3)), "depth": np.zeros((height, width)),
                "semantic": np.zeros((height, width + 1), int),
                "instance": np.zeros((height, width), int)}
    with pytest.raises(ValueError, match=r"view 'view_000'.*semantic must be \(12, 16\)"):
        renders.write_renders(tmp_path / "x", broken, K, keys, 12, 16, CLASSES)


def test_scaled_camera_keeps_pixel_centres():
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    K2, h, w = renders.scaled_camera(K, 96, 128, 0.5)
    assert (h, w) == (48, 64)
    np.testing.assert_allclose(K2, [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def test_top_view_shows_the_highest_surface_and_hides_ceiling():
    # floor square (z=0, class floor) under a small raised table top (z=1, class table)
    floor = trimesh.creation.box(extents=(4.0, 4.0, 0.01))
    top = trimesh.creation.box(extents=(1.0, 1.0, 0.01))
    top.apply_translation((0, 0, 1.0))
    ceiling = trimesh.creation.box(extents=(4.0, 4.0, 0.01))
    ceiling.apply_translation((0, 0, 2.5))
    parts = [floor, top, ceiling]
    v = np.concatenate([p.vertices for p in parts])
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    f = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    sem = np.repeat([2, 5, 3], [len(p.vertices) for p in parts])
    ins = np.where(sem == 5, 1, 0)
    image = figures.panoptic_top_view(v, f, sem, ins, CLASSES, size=101)
    assert image.shape == (101, 101, 3) and image.dtype == np.uint8
    colors = palettes.panoptic_colors(sem, ins, CLASSES)
    centre, corner = image[50, 50].astype(int), image[5, 5].astype(int)
    # flat faces: full shade, so exact class/instance colours
    np.testing.assert_array_equal(centre, colors[sem == 5][0])
    np.testing.assert_array_equal(corner, colors[sem == 2][0])
    covered = (image != 255).any(-1).mean()
    assert covered > 0.95
    with_ceiling = figures.panoptic_top_view(v, f, sem, ins, CLASSES, size=101, hide=())
    np.testing.assert_array_equal(with_ceiling[50, 50], colors[sem == 3][0])


def test_top_view_of_many_small_faces_has_no_holes():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    colors = np.full((len(mesh.vertices), 3), 200, np.uint8)
    image = figures.top_view(mesh.vertices, mesh.faces, colors, size=64,
                             max_candidates=5000)  # many chunks
    yy, xx = np.mgrid[:64, :64]
    disk = (xx - 31.5) ** 2 + (yy - 31.5) ** 2 < 29.0 ** 2
    assert (image[disk] != 255).any(-1).all()
    assert (image[0, 0] == 255).all()


def test_report_has_numbers_tables_and_existing_figures(tmp_path):
    rng = np.random.default_rng(0)
    gt = {"rgb": rng.random((24, 32, 3)), "semantic": rng.integers(0, 6, (24, 32)),
          "instance": rng.integers(0, 4, (24, 32))}
    pred = {"rgb": rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
            "semantic": rng.integers(0, 6, (24, 32)), "instance": rng.integers(0, 4, (24, 32))}
    v, f, sem, ins = labelled_box()
    figs = report.make_figures(tmp_path, CLASSES, comparisons={"000": (gt, pred)},
                               mesh={"vertices": v, "faces": f, "semantic": sem,
                                     "instance": ins}, size=64)
    grid = read_image(figs[next(iter(figs))])
    assert grid.shape[0] > 3 * 24 and grid.shape[1] > 2 * 32
    metrics = {"panoptic": {"pq": 0.41234, "sq": 0.75, "rq": 0.5, "pq_th": 0.3,
                            "per_class": {4: {"pq": 0.25, "tp": 3}}, "protocol": "authors"},
               "miou": 0.6, "macc": 0.7, "mcov": 0.55, "mwcov": 0.65,
               "per_class_iou": np.array([np.nan, 0.5]),
               "mesh": {"acc_m": 0.0123, "comp_m": 0.02, "chamfer_l1_m": 0.01614,
                        "fscore": 0.9, "miou": 0.5, "mcov": float("nan")},
               "num_gt": 12, "render_labels": "association"}
    timings = {"perception": 3.0, "stage1": 300.0, "stage2": 97.0}
    path = report.write_report(tmp_path, metrics, timings, protocol="authors", figures=figs,
                               classes=CLASSES)
    assert path == tmp_path / "eval" / "report.md"
    text = path.read_text()
    for needle in ("41.23", "75.00", "60.00", "65.00", "1.23", "2.00", "1.61", "90.00",
                   "| PQ^s | SQ | RQ | mIoU | mAcc | mCov | mWCov |", "Chamfer-L1 (cm)",
                   "F-score@5cm", "mesh mIoU", "IoU > 0.1", "chair (4)", "25.00",
                   "| num_gt | 12 |", "5.0 min", "75.0",
                   "View labels: `association` (each pixel takes the association's 3D class"):
        assert needle in text, needle
    assert "n/a" in text  # NaN mesh mCov
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(links) == 2
    for link in links:
        assert (path.parent / link).is_file() and link.startswith("figures/")
    saved = json.loads((tmp_path / "eval" / "report_data.json").read_text())
    assert saved["protocol"] == "authors" and saved["metrics"]["mesh"]["mcov"] is None
    assert saved["timings"]["stage1"] == 300.0


def test_report_rejects_percent_values_and_missing_figures(tmp_path):
    with pytest.raises(ValueError, match="'pq'.*fraction in \\[0, 1\\]"):
        report.write_report(tmp_path, {"pq": 41.2}, {}, protocol="panoptic_lifting")
    with pytest.raises(ValueError, match="unit suffix"):
        report.write_report(tmp_path, {"chamfer_l1": 0.01}, {}, protocol="panoptic_lifting")
    with pytest.raises(FileNotFoundError, match="top view"):
        report.write_report(tmp_path, {"pq": 0.4}, {}, protocol="panoptic_lifting",
                            figures={"top view": tmp_path / "nope.png"})
    assert not (tmp_path / "eval" / "report.md").exists()


def test_write_exports_lays_out_the_export_folder(tmp_path):
    from panrecon_jax.config import load_config
    from panrecon_jax.export import stage

    config = load_config("configs/smoke.py")
    v, f, sem, ins = labelled_box()
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    poses = random_poses(np.random.default_rng(5), 3)
    summary = stage.write_exports(
        tmp_path, CLASSES, config.export, mesh={"vertices": v, "faces": f, "semantic": sem,
                                                "instance": ins},
        render_fn=fake_render_fn([]), views={"K": K, "c2w": poses, "height": 24, "width": 32,
                                             "names": ["t0", "t1", "t2"]},
        up=(0.0, 0.0, 1.0))
    out = tmp_path / "export"
    for name in ("panoptic_mesh.ply", "mesh_semantic.ply", "mesh_instance.ply", "panoptic.glb",
                 "pointcloud.ply", "classes.json", "done.json", "renders/t2_panoptic_id.png",
                 f"renders/path_{config.export.path_frames - 1:03d}_rgb.png"):
        assert (out / name).is_file(), name
    assert not (out / "mesh_rgb.ply").exists()  # no rgb given
    assert read_json(out / "done.json")["files"] == summary["files"]
    scale = config.export.render_scale
    image = read_image(out / "renders" / "t0_rgb.png")
    assert image.shape == (round(24 * scale), round(32 * scale), 3)
    cloud = meshes.read_labelled_ply(out / "pointcloud.ply")
    np.testing.assert_array_equal(cloud["panoptic"], sem * 1000 + ins)


def test_up_from_cameras_snaps_to_the_nearest_axis_only_when_close():
    def cams(tilt_deg):
        # cameras looking horizontally (z-up world), pitched down by tilt_deg
        t = np.radians(tilt_deg)
        R = np.array([[1.0, 0, 0], [0, -np.sin(t), np.cos(t)], [0, -np.cos(t), -np.sin(t)]])
        c2w = np.tile(np.eye(4), (3, 1, 1))
        c2w[:, :3, :3] = R
        return c2w
    np.testing.assert_allclose(up_from_cameras(cams(0.0)), [0, 0, 1], atol=1e-12)
    np.testing.assert_array_equal(up_from_cameras(cams(8.0)), [0, 0, 1])
    up = up_from_cameras(cams(30.0))
    np.testing.assert_allclose(up, [0, np.sin(np.radians(30)), np.cos(np.radians(30))],
                               atol=1e-12)


def test_consistent_panoptic_picks_an_instance_of_the_pixels_class():
    """Class head decides the class; the slot is the best instance of that class (never none)."""
    from panrecon_jax.geometry.views import panoptic_from_probs

    thing = np.array([False, False, True, True, True])  # void, wall, chair, table, lamp
    instance_class = np.array([0, 2, 3, 2])  # ids 1 and 3 are chairs, 2 is a table
    sem_scores = np.eye(5)[[2, 1, 3, 4]]  # chair, wall, table, lamp (no lamp instance)
    ins_scores = np.array([[0.0, 0.1, 0.9, 0.5],   # table slot best, chair slot 3 next
                           [0.9, 0.0, 0.0, 0.0],   # wall: no instance
                           [0.9, 0.0, 0.2, 0.1],   # 'none' best, then the table slot
                           [0.0, 0.8, 0.1, 0.0]])  # lamp: no lamp instance -> slot 1, chair
    sem, ins = panoptic_from_probs(sem_scores, ins_scores, thing, instance_class=instance_class)
    np.testing.assert_array_equal(sem, [2, 1, 3, 2])
    np.testing.assert_array_equal(ins, [3, 0, 2, 1])
    sem0, ins0 = panoptic_from_probs(sem_scores, ins_scores, thing)  # independent argmaxes
    np.testing.assert_array_equal(sem0, [2, 1, 3, 4])
    np.testing.assert_array_equal(ins0, [2, 0, 0, 1])
