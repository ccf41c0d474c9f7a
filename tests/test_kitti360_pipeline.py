"""KITTI-360 end to end: a tiny synthetic street written in the KITTI-360 layout, a segment of it
selected with data.first_frame, loaded back and run through stage 1, perception, association."""

from __future__ import annotations

import numpy as np
import pytest

from panrecon_jax import pipeline
from panrecon_jax.config import config_to_dict, load_config
from panrecon_jax.data.kitti360 import load_kitti360, save_kitti360
from panrecon_jax.data.load import load_scene
from panrecon_jax.data.synthetic import make_synthetic_scene
from panrecon_jax.validate import config_problems

SEQ = "2013_05_28_drive_0000_sync"
FIRST_NUMBER = 100  # the written frames are numbered 100, 101, ...
N_FRAMES = 10
SEGMENT_START, SEGMENT_FRAMES = 102, 6  # the segment the pipeline runs on: 102 .. 107


def smoke_sizes() -> dict:
    """{key: value} of configs/smoke.py's field / train / geometry / perception sizes."""
    smoke = config_to_dict(load_config("configs/smoke.py"))
    base = config_to_dict(load_config("configs/base.py"))
    out = {}

    def walk(a, b, prefix):
        for k, v in a.items():
            if isinstance(v, dict):
                walk(v, b[k], prefix + k + ".")
            elif v != b[k]:
                out[prefix + k] = v

    for group in ("field", "train", "geometry", "perception"):
        walk(smoke[group], base[group], group + ".")
    return out


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    """A KITTI-360 folder of a 10-frame, 64 x 48 synthetic street (LiDAR-sparse depth)."""
    config = load_config("configs/synthetic_street.py", {
        "data.synthetic.num_frames": N_FRAMES, "data.synthetic.height": 48,
        "data.synthetic.width": 64, "data.synthetic.street_length_m": 30.0,
        "data.synthetic.mesh_subdivisions": 0, "data.synthetic.offpath_frames": 0})
    street = make_synthetic_scene(config)
    root = tmp_path_factory.mktemp("kitti360")
    save_kitti360(street, root, SEQ, first_number=FIRST_NUMBER)
    return root, street


def test_written_folder_loads_back_the_street(kitti_root):
    root, street = kitti_root
    scene = load_kitti360(root, SEQ, classes=street.classes)
    assert scene.names == [f"{FIRST_NUMBER + i:010d}" for i in range(N_FRAMES)]
    np.testing.assert_allclose(scene.K[0], street.K[0], atol=1e-9)
    np.testing.assert_allclose(scene.c2w, street.c2w, atol=1e-9)
    np.testing.assert_array_equal(scene.rgb[3], street.rgb[3])
    # every LiDAR return lands back on its pixel at its depth (float32 .bin records)
    want, got = np.asarray(street.depth[3]), scene.depth[3]
    np.testing.assert_array_equal(got > 0, want > 0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert 0.01 < np.mean(want > 0) < 0.5  # sparse, as projected Velodyne scans
    np.testing.assert_array_equal(scene.semantic[3], street.semantic[3])
    ins, ref = scene.instance[3], np.asarray(street.instance[3])
    np.testing.assert_array_equal(ins > 0, ref > 0)
    for gid in np.unique(ref[ref > 0]):  # one KITTI id (semanticId * 1000 + id) per instance
        assert len(np.unique(ins[ref == gid])) == 1


def test_first_frame_selects_the_segment(kitti_root):
    root, street = kitti_root
    scene = load_kitti360(root, SEQ, classes=street.classes, first_frame=SEGMENT_START,
                          max_frames=3, frame_stride=2)
    assert scene.names == [f"{n:010d}" for n in (102, 104, 106)]
    np.testing.assert_allclose(scene.c2w, street.c2w[[2, 4, 6]], atol=1e-9)
    with pytest.raises(ValueError, match=r"first_frame=500 is past the last usable frame "
                                         r"\(100\.\.109"):
        load_kitti360(root, SEQ, first_frame=500)


def test_first_frame_is_validated():
    config = load_config("configs/kitti360.py", {"data.first_frame": -1})
    assert any("config.data.first_frame=-1: expected >= 0" in p for p in config_problems(config))
    room = load_config("configs/smoke.py", {"data.first_frame": 5})
    assert any("config.data.first_frame=5 selects a kitti360 segment" in p
               for p in config_problems(room))
    segment = load_config(f"configs/kitti360.py:{SEQ},3000")
    assert segment.data.first_frame == 3000 and segment.data.max_frames == 200
    assert segment.name == f"kitti360_{SEQ}_0000003000"
    with pytest.raises(ValueError, match="first frame number"):
        load_config(f"configs/kitti360.py:{SEQ},x")


def test_pipeline_runs_on_the_segment_through_association(kitti_root, tmp_path):
    root, _ = kitti_root
    config = load_config(f"configs/kitti360.py:{SEQ},{SEGMENT_START}", {
        **smoke_sizes(), "data.path": str(root), "data.max_frames": SEGMENT_FRAMES,
        "data.test_every": 0, "train.stage1_steps": 20, "workdir": str(tmp_path / "run"),
        "pipeline.stop_after": "association"})
    assert not config_problems(config)
    scene = load_scene(config)
    assert scene.names[0] == f"{SEGMENT_START:010d}" and scene.num_frames == SEGMENT_FRAMES
    logs = []
    pipeline.run(config, log=logs.append)
    for stage in ("stage1", "perception", "association"):
        assert any(f"{stage}: done" in line for line in logs), (stage, logs)
    run = tmp_path / "run"
    for rel in ("stage1/mesh.ply", "perception/done.json", "association/done.json"):
        assert (run / rel).is_file(), rel
    assert any("of depth pixels are holes" in line for line in logs)  # sparse LiDAR
    assert any("z-buffer raster of the stage-1 mesh" in line for line in logs)  # the default
    assert not list(run.glob(".hole_depth_*"))  # its memory-mapped file is gone


def test_broken_velodyne_scans_are_named_by_the_frame_checks(kitti_root, tmp_path):
    from panrecon_jax.data.readers import stack_problems

    _, street = kitti_root
    save_kitti360(street.select(np.arange(3)), tmp_path, SEQ)
    scans = tmp_path / "data_3d_raw" / SEQ / "velodyne_points" / "data"
    scene = load_kitti360(tmp_path, SEQ)
    (scans / "0000000001.bin").write_bytes(b"\0" * 10)  # not whole x y z r records
    found, _ = stack_problems(scene.depth, "depth")
    assert found == {"Velodyne scan must hold float32 x y z reflectance records (a multiple "
                     "of 16 bytes), got 10 bytes": [scans / "0000000001.bin"]}
