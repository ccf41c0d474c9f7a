"""Dataset loaders on tiny fixtures in each real on-disk format, plus the real redkitchen-50.

The fixtures image one analytic scene, the world plane z = PLANE_Z seen by tilted cameras,
so loaded depth, K scaling and pose direction are checked numerically: back-projected depth
must land on the plane.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh
from conftest import REDKITCHEN

from panrecon_jax.config import load_config, set_key
from panrecon_jax.data import camera
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.kitti360 import load_kitti360, project_lidar
from panrecon_jax.data.load import SOURCES, load_scene
from panrecon_jax.data.readers import scale_intrinsics
from panrecon_jax.data.replica import load_replica
from panrecon_jax.data.scannet import load_scannet
from panrecon_jax.data.scene import LazyFrames, Scene
from panrecon_jax.data.sevenscenes import load_sevenscenes, save_sevenscenes
from panrecon_jax.workdir import write_bytes, write_png

H, W = 24, 32
K_DEPTH = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
PLANE_Z = 3.0
CLASSES = ClassRegistry.from_specs(["wall|wall|stuff", "chair|chair|thing",
                                    "table|table. desk|thing", "refrigerator|refrigerator|thing"])


def rot(axis: int, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def pose(i: int) -> np.ndarray:
    """Camera i: looks along +z at the plane, tilted, moved along x and z."""
    c2w = np.eye(4)
    c2w[:3, :3] = rot(0, 4.0 + i) @ rot(1, -3.0 * (i % 3))
    c2w[:3, 3] = [0.1 * i, -0.05 * i, 0.2 + 0.03 * i]
    return c2w


def plane_depth(c2w: np.ndarray, K: np.ndarray = K_DEPTH, hw=(H, W)) -> np.ndarray:
    """float64 [H, W] z-depth of the plane z = PLANE_Z seen from c2w."""
    dirs = camera.camera_dirs(K, camera.pixel_grid(*hw))
    world_dz = dirs @ c2w[2, :3]
    return (PLANE_Z - c2w[2, 3]) / world_dz


def assert_on_plane(scene: Scene, tol: float = 2e-3) -> None:
    for i in range(scene.num_frames):
        pts = camera.backproject(scene.depth[i], scene.K[i], scene.c2w[i])
        assert len(pts) > 0.9 * H * W
        np.testing.assert_allclose(pts[:, 2], PLANE_Z, atol=tol)


def mat_text(m) -> str:
    return "\n".join(" ".join(f"{v:.12g}" for v in row) for row in np.atleast_2d(m)) + "\n"


def write_depth_mm(path, depth_m):
    write_png(path, np.rint(depth_m * 1000).astype(np.uint16))


def two_tone(h, w) -> np.ndarray:
    """uint8 RGB: red left half, blue right half."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2, 0] = 255
    img[:, w // 2:, 2] = 255
    return img


# ---- ScanNet --------------------------------------------------------------------------------
TSV = ("id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyu40class\n"
       "1\twall\twall\t8277\t1\t12\twall\n"
       "2\tchair\tchair\t4646\t5\t4\tchair\n"
       "5\tdesk\tdesk\t680\t14\t10\tdesk\n"
       "7\tfridge\trefrigerator\t154\t24\t6\trefridgerator\n"
       "9\tshower curtain\tshower curtain\t140\t28\t13\tshower curtain\n")


def make_scannet(root, n=12, *, labels=True, tsv=True, bad_pose=(3,)):
    """A ScanNet scene 'scene0000_00' under root: colour at 2x the depth resolution."""
    folder = root / "scene0000_00"
    K_color = scale_intrinsics(K_DEPTH, (H, W), (2 * H, 2 * W))
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for name, K in (("intrinsic_depth.txt", K_DEPTH), ("intrinsic_color.txt", K_color)):
        K4 = np.eye(4)
        K4[:3, :3] = K
        (folder / "intrinsic" / name).write_text(mat_text(K4))
    sem = np.zeros((2 * H, 2 * W), np.uint16)
    sem[:, :16], sem[:, 16:32], sem[:, 32:48], sem[:, 48:56], sem[:, 56:] = 1, 2, 5, 7, 9
    inst = np.where(sem > 0, sem * 10, 0).astype(np.uint16)
    for i in range(n):
        cv2.imwrite(str(folder / "color" / f"{i}.jpg"),
                    cv2.cvtColor(two_tone(2 * H, 2 * W), cv2.COLOR_RGB2BGR))
        write_depth_mm(folder / "depth" / f"{i}.png", plane_depth(pose(i)))
        P = np.full((4, 4), -np.inf) if i in bad_pose else pose(i)
        (folder / "pose" / f"{i}.txt").write_text(mat_text(P))
        if labels:
            write_png(folder / "label-filt" / f"{i}.png", sem)
            write_png(folder / "instance-filt" / f"{i}.png", inst)
    if tsv:
        (root / "scannetv2-labels.combined.tsv").write_text(TSV)
    return folder


def test_scannet_sorts_numerically_drops_inf_poses_and_puts_depth_on_the_plane(tmp_path):
    make_scannet(tmp_path)
    with pytest.warns(UserWarning, match=r"not finite.*'3'"):
        scene = load_scannet(tmp_path, "scene0000_00", classes=CLASSES)
    assert scene.names == [str(i) for i in range(12) if i != 3]
    np.testing.assert_allclose(scene.c2w, [pose(int(n)) for n in scene.names], atol=1e-9)
    np.testing.assert_allclose(scene.K[0], K_DEPTH)
    assert scene.rgb.shape == (11, H, W, 3) and scene.depth.shape == (11, H, W)
    assert isinstance(scene.depth, LazyFrames)
    assert_on_plane(scene)


def test_scannet_resizes_colour_and_scales_colour_intrinsics(tmp_path):
    folder = make_scannet(tmp_path, n=2, labels=False, bad_pose=())
    (folder / "intrinsic" / "intrinsic_depth.txt").unlink()
    scene = load_scannet(folder, classes=CLASSES)
    np.testing.assert_allclose(scene.K[0], K_DEPTH, atol=1e-9)
    rgb = scene.rgb[0]
    assert rgb.shape == (H, W, 3)
    assert (rgb[:, : W // 2 - 1, 0] > 200).all() and (rgb[:, : W // 2 - 1, 2] < 50).all()
    assert (rgb[:, W // 2 + 1:, 2] > 200).all() and (rgb[:, W // 2 + 1:, 0] < 50).all()
    assert_on_plane(scene)


def test_scannet_labels_map_through_nyu40_names_and_stuff_has_no_instance(tmp_path):
    make_scannet(tmp_path, n=4, bad_pose=())
    scene = load_scannet(tmp_path, "scene0000_00", classes=CLASSES)
    sem, inst = scene.semantic[1], scene.instance[1]
    assert sem.dtype == np.uint16 and sem.shape == (H, W)
    # columns of the 2x label image: wall | chair | desk | refridgerator | shower curtain
    np.testing.assert_array_equal(sem[0, [0, 7, 8, 15, 16, 23, 24, 27, 28, 31]],
                                  [1, 1, 2, 2, 3, 3, 4, 4, 0, 0])
    np.testing.assert_array_equal(inst[0, [0, 8, 16, 24, 28]], [0, 20, 50, 70, 0])


def test_scannet_without_tsv_skips_labels_with_a_warning(tmp_path):
    make_scannet(tmp_path, n=2, tsv=False, bad_pose=())
    with pytest.warns(UserWarning, match="scannetv2-labels.combined.tsv"):
        scene = load_scannet(tmp_path, "scene0000_00", classes=CLASSES)
    assert not scene.has_labels


def test_scannet_stride_and_max_frames_follow_numeric_order(tmp_path):
    make_scannet(tmp_path, labels=False, bad_pose=())
    scene = load_scannet(tmp_path, "scene0000_00", frame_stride=3, max_frames=3)
    assert scene.names == ["0", "3", "6"]
    np.testing.assert_allclose(scene.c2w[2], pose(6))


def test_scannet_errors_name_the_path(tmp_path):
    folder = make_scannet(tmp_path, n=3, labels=False, bad_pose=())
    with pytest.raises(FileNotFoundError, match="scene9999_00"):
        load_scannet(tmp_path, "scene9999_00")
    (folder / "pose" / "1.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"pose/1\.txt.*16 numbers, found 3"):
        load_scannet(folder)
    (folder / "pose" / "1.txt").unlink()
    with pytest.raises(ValueError, match=r"missing pose for frames \[1\]"):
        load_scannet(folder)
    (folder / "pose" / "1.txt").write_text(mat_text(pose(1)))
    (folder / "depth" / "2.png").write_bytes(b"not a png")
    load_scannet(folder, max_frames=2)  # lazy: the broken frame is not read
    with pytest.raises(ValueError, match=r"depth/2\.png: unreadable"):
        load_scannet(folder)


# ---- KITTI-360 ------------------------------------------------------------------------------
KH, KW = 20, 40
K_KITTI = np.array([[20.0, 0, 19.5], [0, 20.0, 9.5], [0, 0, 1]])
R_RECT = rot(1, 5.0)  # large enough that skipping R_rect moves points a pixel
CAM_TO_VELO = np.eye(4)
CAM_TO_VELO[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # cam z fwd -> velo x fwd, etc.
CAM_TO_VELO[:3, 3] = [0.8, 0.3, -0.2]
STREET = ClassRegistry.from_specs(["road|road|stuff", "car|car|thing", "person|person|thing"])


def rect_to_velo(p_rect: np.ndarray) -> np.ndarray:
    p_cam0 = p_rect @ R_RECT  # R_rect^T p
    return p_cam0 @ CAM_TO_VELO[:3, :3].T + CAM_TO_VELO[:3, 3]


def make_kitti(root, seq="2013_05_28_drive_0000_sync", n=5):
    img_dir = root / "data_2d_raw" / seq / "image_00" / "data_rect"
    velo_dir = root / "data_3d_raw" / seq / "velodyne_points" / "data"
    gt = root / "data_2d_semantics" / "train" / seq / "image_00"
    for d in (img_dir, velo_dir, root / "calibration", root / "data_poses" / seq):
        d.mkdir(parents=True, exist_ok=True)
    P = np.hstack([K_KITTI, np.zeros((3, 1))])
    (root / "calibration" / "perspective.txt").write_text(
        f"S_rect_00: {KW} {KH}\nP_rect_00: {' '.join(map(str, P.ravel()))}\n"
        f"R_rect_00: {' '.join(f'{v:.17g}' for v in R_RECT.ravel())}\n")
    (root / "calibration" / "calib_cam_to_velo.txt").write_text(
        " ".join(f"{v:.17g}" for v in CAM_TO_VELO[:3].ravel()) + "\n")
    # frame 0 has no pose: skipped. Points given in the rectified camera frame.
    (root / "data_poses" / seq / "cam0_to_world.txt").write_text("".join(
        f"{f} " + " ".join(f"{v:.12g}" for v in pose(f).ravel()) + "\n" for f in range(1, n)))
    p_rect = np.array([[1.1, 0.6, 10.0],  # pixel (u, v) = (21.7, 10.7) -> [11, 22], z 10
                       [2.2, 1.2, 20.0],  # same pixel, farther: hidden
                       [-2.1, 0.1, 5.0],  # pixel (11.1, 9.9) -> [10, 11], z 5
                       [0.0, 0.0, -3.0],  # behind the camera
                       [50.0, 0.0, 5.0]])  # outside the image
    pts = np.hstack([rect_to_velo(p_rect), np.ones((5, 1))]).astype(np.float32)
    sem = np.full((KH, KW), 23, np.uint8)  # sky
    sem[10:, :] = 7  # road
    sem[10:, 30:] = 26  # car
    inst = np.where(sem == 26, 26 * 1000 + 3, sem.astype(np.uint16) * 1000).astype(np.uint16)
    for f in range(n):
        cv2.imwrite(str(img_dir / f"{f:010d}.png"), np.full((KH, KW, 3), 40 * f, np.uint8))
        pts.tofile(velo_dir / f"{f:010d}.bin")
        write_png(gt / "semantic" / f"{f:010d}.png", sem.astype(np.uint16))
        write_png(gt / "instance" / f"{f:010d}.png", inst)
    return root


def test_kitti_lidar_lands_on_the_right_pixel_nearest_first(tmp_path):
    make_kitti(tmp_path)
    with pytest.warns(UserWarning, match="1 images without a pose"):
        scene = load_kitti360(tmp_path, "2013_05_28_drive_0000_sync", classes=STREET)
    assert scene.outdoor and scene.names == [f"{f:010d}" for f in range(1, 5)]
    np.testing.assert_allclose(scene.c2w[0], pose(1), atol=1e-9)
    np.testing.assert_allclose(scene.K[0], K_KITTI)
    d = scene.depth[0]
    assert d.shape == (KH, KW)
    np.testing.assert_allclose([d[11, 22], d[10, 11]], [10.0, 5.0], rtol=1e-6)
    assert np.count_nonzero(d) == 2


def test_kitti_depth_max_drops_far_points():
    velo_to_rect = np.eye(4)
    pts = np.array([[0.0, 0.0, 4.0], [0.0, 0.0, 9.0], [1.0, 0.0, 8.0]])
    d = project_lidar(pts, velo_to_rect, K_KITTI, (KH, KW), depth_max=6.0)
    assert d[10, 20] == 4.0 and np.count_nonzero(d) == 1


def test_kitti_labels_map_by_label_name_with_panoptic_instances(tmp_path):
    make_kitti(tmp_path)
    with pytest.warns(UserWarning):
        scene = load_kitti360(tmp_path, "2013_05_28_drive_0000_sync", classes=STREET,
                              max_frames=2)
    sem, inst = scene.semantic[1], scene.instance[1]
    np.testing.assert_array_equal(sem[[0, 15, 15], [0, 0, 35]], [0, 1, 2])  # sky, road, car
    np.testing.assert_array_equal(inst[[0, 15, 15], [0, 0, 35]], [0, 0, 26003])


# ---- 7-Scenes -------------------------------------------------------------------------------
def plane_scene(n=3, *, labels=True) -> Scene:
    depth = np.stack([plane_depth(pose(i)) for i in range(n)]).astype(np.float32)
    depth[:, 0, 0] = 0.0
    rgb = np.random.default_rng(0).integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    sem = np.zeros((n, H, W), np.uint16)
    sem[:, :, 10:20], sem[:, :, 20:] = 1, 4
    inst = np.where(sem == 4, 7, 0).astype(np.uint16)
    mesh = trimesh.creation.box()
    mesh.vertex_attributes["semantic"] = np.array([1, 2] * 4, np.uint16)
    mesh.vertex_attributes["instance"] = np.array([0, 300] * 4, np.uint16)
    return Scene(rgb=rgb, depth=depth, K=K_DEPTH, c2w=np.stack([pose(i) for i in range(n)]),
                 names=[f"frame-{10 * i:06d}" for i in range(n)], classes=CLASSES,
                 semantic=sem if labels else None, instance=inst if labels else None,
                 gt_mesh=mesh if labels else None)


def test_sevenscenes_round_trip_keeps_frames_labels_and_mesh(tmp_path):
    src = plane_scene()
    save_sevenscenes(src, tmp_path)
    scene = load_sevenscenes(tmp_path)
    assert scene.names == src.names
    np.testing.assert_array_equal(scene.rgb[:], src.rgb)
    np.testing.assert_allclose(scene.depth[:], src.depth, atol=5e-4)
    assert scene.depth[0][0, 0] == 0
    np.testing.assert_allclose(scene.c2w, src.c2w, atol=1e-12)
    np.testing.assert_allclose(scene.K, src.K)
    assert scene.classes == CLASSES
    np.testing.assert_array_equal(scene.semantic[:], src.semantic)
    np.testing.assert_array_equal(scene.instance[:], src.instance)
    np.testing.assert_allclose(scene.gt_mesh.vertices, src.gt_mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(scene.gt_mesh.vertex_attributes["instance"], [0, 300] * 4)
    assert_on_plane(scene)


def test_sevenscenes_remaps_labels_onto_the_config_classes(tmp_path):
    save_sevenscenes(plane_scene(), tmp_path, color_format="jpg")
    other = ClassRegistry.from_specs(["refrigerator|fridge|thing", "wall|wall|stuff"])
    scene = load_sevenscenes(tmp_path, classes=other)
    sem, inst = scene.semantic[0], scene.instance[0]
    np.testing.assert_array_equal(sem[0, [0, 10, 20]], [0, 2, 1])
    np.testing.assert_array_equal(inst[0, [10, 20]], [0, 7])
    np.testing.assert_array_equal(scene.gt_mesh.vertex_attributes["semantic"], [2, 0] * 4)
    np.testing.assert_array_equal(scene.gt_mesh.vertex_attributes["instance"], [0, 0] * 4)
    assert np.abs(scene.rgb[0].astype(int) - plane_scene().rgb[0]).mean() < 60  # lossy JPG


def test_sevenscenes_invalid_depth_and_broken_files_are_reported(tmp_path):
    save_sevenscenes(plane_scene(labels=False), tmp_path)
    raw = cv2.imread(str(tmp_path / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    raw[5, 5] = 65535
    write_png(tmp_path / "frame-000000.depth.png", raw)
    assert load_sevenscenes(tmp_path).depth[0][5, 5] == 0
    write_bytes(tmp_path / "camera-intrinsics.txt", b"585 0 320\n0 585 240\n")
    with pytest.raises(ValueError, match=r"camera-intrinsics\.txt.*9 numbers, found 6"):
        load_sevenscenes(tmp_path)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_sevenscenes(tmp_path / "nowhere")


def test_save_sevenscenes_refuses_depth_that_overflows_uint16(tmp_path):
    scene = plane_scene(labels=False)
    scene.depth = np.asarray(scene.depth) * 30  # ~ 90 m
    with pytest.raises(ValueError, match="depth_scale"):
        save_sevenscenes(scene, tmp_path)


# ---- Replica --------------------------------------------------------------------------------
K_REPLICA = np.array([[16.0, 0, 15.5], [0, 16.0, 11.5], [0, 0, 1]])


def make_replica(root, n=4):
    for sub in ("rgb", "depth", "semantic_class", "semantic_instance"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "traj_w_c.txt").write_text("".join(
        " ".join(f"{v:.12g}" for v in pose(i).ravel()) + "\n" for i in range(n)))
    sem = np.zeros((H, W), np.uint8)
    sem[:, 8:16], sem[:, 16:] = 3, 5
    for i in range(n):
        write_png(root / "rgb" / f"rgb_{i}.png", two_tone(H, W))
        write_depth_mm(root / "depth" / f"depth_{i}.png", plane_depth(pose(i), K_REPLICA))
        write_png(root / "semantic_class" / f"semantic_class_{i}.png", sem)
        write_png(root / "semantic_instance" / f"semantic_instance_{i}.png",
                  (sem.astype(np.uint16) * 11))
    return root


def test_replica_intrinsics_from_90_degree_fov_and_labels_by_name(tmp_path):
    make_replica(tmp_path)
    names = ["void", "a", "b", "chair", "c", "wall"]
    scene = load_replica(tmp_path, classes=CLASSES, label_names=names)
    np.testing.assert_allclose(scene.K[0], K_REPLICA)
    assert_on_plane(scene)
    np.testing.assert_array_equal(scene.semantic[2][0, [0, 8, 16]], [0, 2, 1])
    np.testing.assert_array_equal(scene.instance[2][0, [0, 8, 16]], [0, 33, 0])
    raw = load_replica(tmp_path, classes=CLASSES, raw_labels=True, frame_stride=2)
    assert raw.names == ["0", "2"]
    np.testing.assert_array_equal(raw.semantic[1][0, [0, 8, 16]], [0, 3, 0])  # 5 > C: void
    with pytest.warns(UserWarning, match="label_names"):
        assert not load_replica(tmp_path, classes=CLASSES).has_labels


def test_replica_pose_count_mismatch_is_an_error(tmp_path):
    make_replica(tmp_path)
    (tmp_path / "depth" / "depth_3.png").unlink()
    with pytest.raises(ValueError, match=r"4 poses.*depth_0 \.\. depth_3"):
        load_replica(tmp_path)


# ---- dispatch -------------------------------------------------------------------------------
def test_load_scene_dispatches_and_rejects_unknown_sources(tmp_path):
    save_sevenscenes(plane_scene(), tmp_path / "s")
    config = load_config("configs/sevenscenes.py", {"data.path": str(tmp_path / "s")})
    scene = load_scene(config)
    assert scene.num_frames == 3
    assert scene.classes == ClassRegistry.from_specs(config.data.classes)
    # chair is class 2 in the fixture, 4 in the room classes; refrigerator is not a room class
    assert scene.semantic[0][0, 10] == 1 and scene.semantic[0][0, 20] == 0
    set_key(config, "data.source", "nuscenes")
    with pytest.raises(ValueError, match="replica"):
        load_scene(config)
    assert set(SOURCES) >= {"scannet", "kitti360", "sevenscenes", "replica"}


def test_synthetic_scene_round_trips_through_the_sevenscenes_writer(tmp_path):
    pytest.importorskip("panrecon_jax.data.synthetic")
    config = load_config("configs/smoke.py", {"data.synthetic.num_frames": 4})
    scene = load_scene(config)
    save_sevenscenes(scene, tmp_path)
    back = load_sevenscenes(tmp_path)
    assert back.num_frames == scene.num_frames and back.classes == scene.classes
    np.testing.assert_array_equal(back.rgb[:], np.asarray(scene.rgb[:]))
    np.testing.assert_allclose(back.depth[:], np.asarray(scene.depth[:]), atol=5e-4)
    np.testing.assert_allclose(back.c2w, scene.c2w, atol=1e-12)
    if scene.has_labels:
        np.testing.assert_array_equal(back.semantic[:], np.asarray(scene.semantic[:]))
        np.testing.assert_array_equal(back.instance[:], np.asarray(scene.instance[:]))
    if scene.gt_mesh is not None:
        for key in ("semantic", "instance"):
            np.testing.assert_array_equal(back.gt_mesh.vertex_attributes[key],
                                          scene.gt_mesh.vertex_attributes[key])


# ---- real data: redkitchen-50 ---------------------------------------------------------------
needs_redkitchen = pytest.mark.skipif(not REDKITCHEN.is_dir(), reason="redkitchen-50 absent")


def depth_agreement(dA, dB, K, cA, cB, tol=0.05) -> float:
    """Share of frame A's points seen with valid depth in B whose z agrees within tol m."""
    uv, z = camera.project(camera.backproject(dA, K, cA, stride=4), K, cB)
    u, v = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    inside = (z > 0) & (u >= 0) & (u < dB.shape[1]) & (v >= 0) & (v < dB.shape[0])
    zb = dB[v[inside], u[inside]]
    ok = zb > 0
    return float(np.mean(np.abs(z[inside][ok] - zb[ok]) < tol))


@needs_redkitchen
def test_redkitchen_frames_intrinsics_and_depth_statistics():
    scene = load_sevenscenes(REDKITCHEN)
    assert scene.num_frames == 50 and scene.rgb.shape == (50, 480, 640, 3)
    assert scene.K[0, 0, 0] == 585 and scene.K[0, 1, 1] == 585
    depth = scene.depth[::5]
    assert 0.08 < np.mean(depth == 0) < 0.14
    assert 3.0 < np.percentile(depth[depth > 0], 99.5) < 4.5


@needs_redkitchen
def test_redkitchen_depth_reprojects_into_the_next_frame():
    """Would fail with transposed or inverted poses, or a depth scale off by 2x."""
    scene = load_sevenscenes(REDKITCHEN)
    half = load_sevenscenes(REDKITCHEN, depth_scale=2000.0)
    pairs = range(0, 46, 4)
    D, Dh = scene.depth[:], half.depth[:]
    transposed = scene.c2w.copy()
    transposed[:, :3, :3] = np.swapaxes(transposed[:, :3, :3], 1, 2)
    variants = {"right": (D, scene.c2w), "transposed": (D, transposed),
                "inverted": (D, np.linalg.inv(scene.c2w)), "half depth": (Dh, scene.c2w)}
    score = {k: [depth_agreement(d[i], d[i + 2], scene.K[0], c[i], c[i + 2]) for i in pairs]
             for k, (d, c) in variants.items()}
    assert np.median(score["right"]) > 0.8 and min(score["right"]) > 0.6, score["right"]
    for k in ("transposed", "inverted", "half depth"):
        assert np.median(score[k]) < 0.5, (k, score[k])
