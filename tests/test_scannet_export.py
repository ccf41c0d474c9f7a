"""export/scannet/: ScanNet benchmark files, NYU40 ids by name, label transfer, confidences;
and the labelled PLYs read by plyfile and trimesh with their label properties."""

import numpy as np
import plyfile
import pytest
import trimesh

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import meshes, scannet
from panrecon_jax.workdir import save_npz

CLASSES = ClassRegistry.from_specs([
    "wall|wall|stuff", "floor|floor|stuff", "chair|chair|thing", "table|table. desk|thing",
    "plant|plant|thing", "fridge|fridge. refrigerator|thing"])


def labelled_grid():
    """A 20 x 20 vertex floor patch with two chairs, a table and a plant on it."""
    x, y = np.meshgrid(np.arange(20) * 0.1, np.arange(20) * 0.1, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(400)], -1)
    sem = np.full(400, 2)
    ins = np.zeros(400, int)
    for k, (cls, box) in enumerate([(3, (0, 5)), (3, (6, 10)), (4, (11, 15)), (5, (16, 20))]):
        sel = (x.ravel() >= box[0] * 0.1 - 1e-9) & (x.ravel() < box[1] * 0.1 - 1e-9) & \
            (y.ravel() < 0.5)
        sem[sel], ins[sel] = cls, k + 1
    return v, sem, ins


def read_lines(path):
    return path.read_text().splitlines()


def test_nyu40_ids_by_name_or_prompt_word():
    table = scannet.nyu40_ids(CLASSES)
    # void, wall 1, floor 2, chair 5, table 7, plant: no NYU40 name, fridge via 'refrigerator'
    np.testing.assert_array_equal(table, [0, 1, 2, 5, 7, 0, 24])


def test_files_parse_one_line_per_vertex_masks_binary_ids_valid(tmp_path):
    v, sem, ins = labelled_grid()
    conf = np.array([1.0, 0.9, 0.8, 0.7, 0.6])
    files = scannet.write_scannet(tmp_path, "scene0000_00", v, sem, ins, CLASSES,
                                  confidence=conf)
    labels = np.array(read_lines(tmp_path / "semantic" / "scene0000_00.txt"), int)
    assert len(labels) == len(v)
    np.testing.assert_array_equal(labels, scannet.nyu40_ids(CLASSES)[sem])
    assert set(labels) <= set(scannet.NYU40.values()) | {0}
    lines = read_lines(tmp_path / "instance" / "scene0000_00.txt")
    # the plant (instance 4) has no NYU40 class: not written
    assert [ln.split()[1:] for ln in lines] == [["5", "0.9000"], ["5", "0.8000"],
                                                ["7", "0.7000"]]
    for ln, k in zip(lines, (1, 2, 3)):
        mask_file = tmp_path / "instance" / ln.split()[0]
        assert mask_file.name == f"scene0000_00_{k:03d}.txt"
        mask = np.array(read_lines(mask_file), int)
        assert len(mask) == len(v) and set(np.unique(mask)) == {0, 1}
        np.testing.assert_array_equal(mask, ins == k)
    readme = (tmp_path / "README.md").read_text()
    assert "plant" in readme and "instances left out: [4]" in readme
    assert "mean score of the 2D masks" in readme
    assert all(p.is_file() for p in files)


def test_labels_transfer_to_a_given_mesh_by_nearest_vertex(tmp_path):
    v, sem, ins = labelled_grid()
    rng = np.random.default_rng(0)
    target = v[rng.permutation(len(v))[:250]] + rng.uniform(-0.03, 0.03, (250, 3))
    mesh_path = tmp_path / "scene0000_00_vh_clean_2.ply"
    trimesh.Trimesh(vertices=target, faces=np.zeros((0, 3), int), process=False).export(
        mesh_path)
    scannet.write_scannet(tmp_path / "out", "scene0000_00", v, sem, ins, CLASSES,
                          target_mesh=mesh_path)
    nearest = np.argmin(np.linalg.norm(target[:, None] - v[None], axis=-1), axis=1)
    labels = np.array(read_lines(tmp_path / "out" / "semantic" / "scene0000_00.txt"), int)
    assert len(labels) == 250
    np.testing.assert_array_equal(labels, scannet.nyu40_ids(CLASSES)[sem[nearest]])
    lines = read_lines(tmp_path / "out" / "instance" / "scene0000_00.txt")
    assert all(ln.endswith(" 1.0000") for ln in lines)  # no confidence given
    first = np.array(read_lines(tmp_path / "out" / "instance" / lines[0].split()[0]), int)
    np.testing.assert_array_equal(first, ins[nearest] == 1)
    assert "no association scores" in (tmp_path / "out" / "README.md").read_text()
    with pytest.raises(FileNotFoundError, match="config.export.scannet_mesh"):
        scannet.write_scannet(tmp_path / "x", "s", v, sem, ins, CLASSES,
                              target_mesh=tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="scene name"):
        scannet.write_scannet(tmp_path / "x", "a/b", v, sem, ins, CLASSES)


def test_rewrite_drops_masks_of_an_earlier_export(tmp_path):
    v, sem, ins = labelled_grid()
    scannet.write_scannet(tmp_path, "s", v, sem, ins, CLASSES)
    scannet.write_scannet(tmp_path, "s", v, sem, np.where(ins == 2, 0, ins), CLASSES)
    names = sorted(p.name for p in (tmp_path / "instance" / "pred_mask").iterdir())
    assert names == ["s_001.txt", "s_003.txt"]


def test_confidence_is_the_mean_matched_mask_score(tmp_path):
    scores = np.array([[0, 0.9, 0.0, 0.5], [0, 0.7, 0.0, 0.0]], np.float32)
    save_npz(tmp_path / "association" / "scores.npz", instance_score=scores)
    conf = scannet.association_confidence(tmp_path, 6)
    np.testing.assert_allclose(conf, [1.0, 0.8, 1.0, 0.5, 1.0, 1.0], rtol=1e-6)
    assert scannet.association_confidence(tmp_path / "none", 3) is None
    # ids 4 and 5 were split off ids 1 and 3 (3D labels only, in no frame): their parents'
    save_npz(tmp_path / "association" / "vertices.npz",
             instance_parent=np.array([0, 1, 2, 3, 1, 3]))
    conf = scannet.association_confidence(tmp_path, 6)
    np.testing.assert_allclose(conf, [1.0, 0.8, 1.0, 0.5, 0.8, 0.5], rtol=1e-6)


def test_write_exports_writes_viewer_and_scannet_files(tmp_path):
    from panrecon_jax.config import load_config
    from panrecon_jax.export import stage

    config = load_config("configs/smoke.py")
    mesh = trimesh.creation.box(extents=(2.0, 3.0, 1.0)).subdivide()
    v = np.asarray(mesh.vertices)
    sem = np.where(v[:, 2] < -0.49, 2, 3)
    ins = np.where(sem == 3, 1 + (v[:, 0] > 0), 0)
    stage.write_exports(tmp_path / "scene0042_00", CLASSES, config.export,
                        mesh={"vertices": v, "faces": np.asarray(mesh.faces), "semantic": sem,
                              "instance": ins}, scene="scene0042_00")
    out = tmp_path / "scene0042_00" / "export"
    assert (out / "viewer.html").is_file()
    labels = read_lines(out / "scannet" / "semantic" / "scene0042_00.txt")
    assert len(labels) == len(v)
    assert len(read_lines(out / "scannet" / "instance" / "scene0042_00.txt")) == 2


@pytest.mark.parametrize("name", ["panoptic_mesh.ply", "pointcloud.ply"])
def test_labelled_plys_load_with_label_properties_in_plyfile_and_trimesh(tmp_path, name):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    sem = np.where(v[:, 2] > 0, 3, 2)
    ins = np.where(sem == 3, 1 + (v[:, 0] > 0), 0)
    rgb = np.full((len(v), 3), 90, np.uint8)
    path = tmp_path / name
    if name == "panoptic_mesh.ply":
        meshes.write_panoptic_mesh(path, v, f, sem, ins, CLASSES, rgb=rgb)
    else:
        meshes.write_pointcloud(path, v, rgb, sem, ins, CLASSES)
    ply = plyfile.PlyData.read(str(path))
    vert = ply["vertex"].data
    for key, want in (("semantic", sem), ("instance", ins), ("panoptic", sem * 1000 + ins)):
        np.testing.assert_array_equal(vert[key], want)
    loaded = trimesh.load(path, process=False)
    assert len(loaded.vertices) == len(v)
    if name == "panoptic_mesh.ply":
        assert isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) == len(f)
    else:
        assert isinstance(loaded, trimesh.PointCloud)
    # trimesh keeps the PLY's extra vertex properties in its raw metadata
    raw = loaded.metadata["_ply_raw"]["vertex"]["data"]
    for key, want in (("semantic", sem), ("instance", ins), ("panoptic", sem * 1000 + ins)):
        np.testing.assert_array_equal(np.asarray(raw[key]).reshape(-1), want)
    np.testing.assert_array_equal(np.asarray(loaded.colors if name == "pointcloud.ply"
                                             else loaded.visual.vertex_colors)[:, :3], rgb)
