"""Loaders for the layouts scans are published in: 3DMatch / 7-Scenes sequences, TUM RGB-D,
nerfstudio transforms.json, Replica as NICE-SLAM ships it.

Each test writes one tiny synthetic room in a layout with the writers of
experiments/make_format_examples.py (from the published format descriptions, not from the
loaders' code), and checks that the loader gives the same world points as
the flat 7-Scenes loader on the same frames: poses, camera axes, depth units and K all right.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from experiments.make_format_examples import (H, N, TUM_T0, W, write_flat_room,
                                              write_nerfstudio, write_replica_nice,
                                              write_sequences, write_tum)
from panrecon_jax.config import load_config
from panrecon_jax.data import camera
from panrecon_jax.data.load import load_scene
from panrecon_jax.data.nerfstudio import load_nerfstudio
from panrecon_jax.data.replica import load_replica, load_replica_nice
from panrecon_jax.data.sevenscenes import load_sevenscenes
from panrecon_jax.data.tum import CAMERAS, ROS_DEFAULT, load_tum


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    """(folder, Scene) of a tiny room written and re-read in the flat 7-Scenes layout."""
    return write_flat_room(tmp_path_factory.mktemp("flat") / "room")


def world_points(scene, i):
    return camera.backproject(scene.depth[i], scene.K[i], scene.c2w[i])


def assert_same_points(scene, ref, frames=None, atol=1e-3):
    """Frame k of `scene` back-projects onto the points of frame frames[k] of `ref`."""
    frames = range(ref.num_frames) if frames is None else frames
    assert scene.num_frames == len(frames)
    for k, i in enumerate(frames):
        got, want = world_points(scene, k), world_points(ref, i)
        assert got.shape == want.shape and len(want) > 0.9 * H * W
        np.testing.assert_allclose(got, want, atol=atol)


def fx_fy_cx_cy(K):
    return (K[0, 0], K[1, 1], K[0, 2], K[1, 2])


# ---- 3DMatch / 7-Scenes as published ----------------------------------------------------------
def test_3dmatch_scene_folder_loads_every_sequence_with_the_intrinsics_above(flat, tmp_path):
    folder, ref = flat
    scene = load_sevenscenes(write_sequences(folder, tmp_path / "kitchen"))
    assert scene.names == ["seq-01_frame-000000", "seq-01_frame-000001",
                           "seq-02_frame-000002", "seq-02_frame-000003"]
    assert_same_points(scene, ref)
    np.testing.assert_array_equal(scene.semantic[3], ref.semantic[3])
    np.testing.assert_array_equal(scene.instance[2], ref.instance[2])
    one = load_sevenscenes(tmp_path / "kitchen" / "seq-02")  # K found one level up
    assert one.names == ["frame-000002", "frame-000003"]
    assert_same_points(one, ref, [2, 3])
    strided = load_sevenscenes(tmp_path / "kitchen", frame_stride=2, max_frames=2)
    assert strided.names == ["seq-01_frame-000000", "seq-02_frame-000002"]


def test_7scenes_without_intrinsics_uses_the_kinect_defaults_with_a_warning(flat, tmp_path):
    folder, ref = flat
    scene_dir = write_sequences(folder, tmp_path / "chess")
    (scene_dir / "camera-intrinsics.txt").unlink()
    with pytest.warns(UserWarning, match=r"fx = fy = 585, cx = 320, cy = 240"):
        scene = load_sevenscenes(scene_dir)
    np.testing.assert_allclose(scene.K[0], [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    given = load_sevenscenes(scene_dir, intrinsics=fx_fy_cx_cy(ref.K[0]))  # no warning needed
    assert_same_points(given, ref)
    (scene_dir / "seq-01" / "frame-000001.depth.png").unlink()
    (scene_dir / "seq-01" / "frame-000000.depth.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"seq-01.*no frame-XXXXXX\.depth\.png"):
        load_sevenscenes(scene_dir, intrinsics=(1, 1, 0, 0))
    with pytest.raises(FileNotFoundError, match="no seq-XX/ sub-folders"):
        load_sevenscenes(scene_dir / "seq-01")


def test_flat_layout_finds_no_intrinsics_in_its_parent(flat, tmp_path):
    folder, _ = flat
    shutil.copytree(folder, tmp_path / "room")
    (tmp_path / "room" / "camera-intrinsics.txt").rename(tmp_path / "camera-intrinsics.txt")
    with pytest.warns(UserWarning, match="585"):
        load_sevenscenes(tmp_path / "room")


def test_data_intrinsics_replaces_any_loaders_K(flat):
    folder, ref = flat
    config = load_config("configs/sevenscenes.py", {"data.path": str(folder),
                                                    "data.depth_max": 0.0,
                                                    "data.intrinsics": (40.0, 41.0, 15.0, 11.0)})
    np.testing.assert_allclose(load_scene(config).K[2], [[40, 0, 15], [0, 41, 11], [0, 0, 1]])
    bad = load_config("configs/sevenscenes.py", {"data.path": str(folder),
                                                 "data.intrinsics": (40.0, 41.0, 15.0)})
    with pytest.raises(ValueError, match=r"data\.intrinsics.*4 numbers"):
        load_scene(bad)
    synthetic = load_config("configs/smoke.py", {"data.intrinsics": (40.0, 41.0, 15.0, 11.0)})
    with pytest.raises(ValueError, match="fov_deg"):
        load_scene(synthetic)


# ---- TUM RGB-D ------------------------------------------------------------------------------
def test_tum_associates_by_timestamp_and_matches_the_7scenes_points(flat, tmp_path):
    _, ref = flat
    folder = write_tum(ref, tmp_path / "rgbd_dataset_freiburg1_room")
    with pytest.warns(UserWarning, match="1 of 5 colour frames"):
        scene = load_tum(folder, intrinsics=fx_fy_cx_cy(ref.K[0]))
    assert scene.names == [f"{TUM_T0 + 0.1 * i + 0.007:.6f}" for i in range(N)]
    assert_same_points(scene, ref)
    np.testing.assert_array_equal(scene.rgb[1], ref.rgb[1])
    with pytest.warns(UserWarning, match="colour frames"):  # rgb 7 ms after depth: kept
        assert load_tum(folder, max_time_diff_s=0.008, intrinsics=(30, 30, 16, 12)).num_frames == N
    with pytest.raises(ValueError, match=r"no colour frame has a depth frame.*0\.005"):
        load_tum(folder, max_time_diff_s=0.005)


def test_tum_intrinsics_follow_the_sequence_name(flat, tmp_path):
    _, ref = flat
    for cam in ("1", "2", "3"):
        folder = write_tum(ref, tmp_path / f"rgbd_dataset_freiburg{cam}_desk")
        with pytest.warns(UserWarning, match="colour frames"):
            scene = load_tum(folder)
        assert fx_fy_cx_cy(scene.K[0]) == CAMERAS[cam]
    folder = write_tum(ref, tmp_path / "my_kinect")
    with pytest.warns(UserWarning, match="ROS default"):
        scene = load_tum(folder, depth_scale=5000.0)
    assert fx_fy_cx_cy(scene.K[0]) == ROS_DEFAULT


def test_tum_config_and_bad_lines_name_the_file(flat, tmp_path):
    _, ref = flat
    folder = write_tum(ref, tmp_path / "rgbd_dataset_freiburg2_x")
    config = load_config(f"configs/tum.py:{folder}",
                         {"data.intrinsics": tuple(map(float, fx_fy_cx_cy(ref.K[0])))})
    with pytest.warns(UserWarning, match="colour frames"):
        scene = load_scene(config)
    assert_same_points(scene, ref)
    with pytest.warns(UserWarning, match="5000 units per metre"):
        half = load_tum(folder, depth_scale=1000.0, intrinsics=(30, 30, 16, 12))
    assert half.depth[0].max() > 4 * scene.depth[0].max()
    with open(folder / "groundtruth.txt", "a") as f:
        f.write("1305031103.0 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt:\d+: expected 'timestamp tx ty tz"):
        load_tum(folder)


# ---- nerfstudio -----------------------------------------------------------------------------
@pytest.mark.parametrize("npy", [False, True])
def test_nerfstudio_converts_opengl_poses_and_scales_K_to_the_depth(flat, tmp_path, npy):
    _, ref = flat
    folder = write_nerfstudio(ref, tmp_path / "scan", npy=npy)
    scene = load_nerfstudio(folder)
    assert scene.names == [f"frame_{i + 1:05d}" for i in range(N)]
    np.testing.assert_allclose(scene.K[0], ref.K[0], atol=1e-9)
    assert_same_points(scene, ref)
    assert scene.rgb.shape == (N, H, W, 3)
    assert np.abs(scene.rgb[2].astype(int) - ref.rgb[2]).mean() < 1.0


def test_nerfstudio_config_and_errors(flat, tmp_path):
    _, ref = flat
    folder = write_nerfstudio(ref, tmp_path / "scan")
    assert_same_points(load_scene(load_config(f"configs/nerfstudio.py:{folder}")), ref)
    meta = json.loads((folder / "transforms.json").read_text())
    del meta["frames"][1]["depth_file_path"]
    (folder / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"transforms\.json: frame 1 lacks \['depth_file_path'\]"):
        load_nerfstudio(folder)
    del meta["frames"][1]
    del meta["fl_x"]
    (folder / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"has no \['fl_x'\]"):
        load_nerfstudio(folder)


# ---- Replica, NICE-SLAM layout --------------------------------------------------------------
def test_replica_nice_layout_by_name_and_auto_detected(flat, tmp_path):
    _, ref = flat
    folder = write_replica_nice(ref, tmp_path)
    scene = load_replica_nice(folder)
    assert scene.names == [f"frame{i:06d}" for i in range(N)]
    assert_same_points(scene, ref)
    assert_same_points(load_replica(tmp_path / "Replica", "room0"), ref)
    for source in ("replica", "replica_nice"):
        config = load_config("configs/base.py", {"data.source": source,
                                                 "data.path": str(tmp_path / "Replica"),
                                                 "data.scene": "room0", "data.max_frames": 2})
        assert_same_points(load_scene(config), ref, [0, 1])
    (tmp_path / "Replica" / "cam_params.json").unlink()
    with pytest.raises(FileNotFoundError, match="cam_params.json not found"):
        load_replica_nice(folder)


def test_data_intrinsics_applies_to_scannet_and_is_refused_for_kitti(tmp_path):
    from test_loaders import make_scannet

    make_scannet(tmp_path, n=2, labels=False, bad_pose=())
    config = load_config("configs/scannet.py:scene0000_00",
                         {"data.path": str(tmp_path), "data.frame_stride": 1,
                          "data.intrinsics": (31.0, 32.0, 15.0, 11.0)})
    np.testing.assert_allclose(load_scene(config).K[1], [[31, 0, 15], [0, 32, 11], [0, 0, 1]])
    kitti = load_config("configs/kitti360.py", {"data.path": str(tmp_path),
                                                "data.intrinsics": (31.0, 32.0, 15.0, 11.0)})
    with pytest.raises(ValueError, match="perspective.txt"):
        load_scene(kitti)
