"""experiments/import_masks.py: each tool format round-trips into the precomputed format and
reads back through the precomputed reader with the right classes, scores and pixels."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.import_masks import main as import_main
from experiments.import_masks import parse_classes
from experiments.make_format_examples import (example_masks, write_coco, write_grounded_sam,
                                              write_instance_csv, write_instance_pngs)
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.synthetic_room import ROOM_CLASSES
from panrecon_jax.perception.importers import (frame_name_of, import_masks,
                                               parse_instance_png_name, parse_scored_label)
from panrecon_jax.perception.precomputed import read_frame_labels
from panrecon_jax.workdir import write_png

REGISTRY = ClassRegistry.from_specs(ROOM_CLASSES)
MASKS = example_masks()
H, W = MASKS["frame-000000"][0][0].shape


def masks_of(name):
    return {label: m for m, label, _ in MASKS[name]}


def expected(name):
    """{class: (pixels bool [H, W], score)} the precomputed reader must give for a frame:
    unknown 'lampshade' left out, 'couch' read as sofa, the chair over the table."""
    m = masks_of(name)
    if name == "frame-000000":
        return {"chair": (m["chair"], 0.9), "table": (m["table"] & ~m["chair"], 0.6)}
    return {"sofa": (m["couch"], 0.75), "chair": (m["chair"], 0.35)}


def at_size(pixels, size):
    """bool mask [H, W] nearest-resized to size (H', W'), as cv2.INTER_NEAREST does."""
    ys = (np.arange(size[0]) * pixels.shape[0] // size[0])[:, None]
    xs = (np.arange(size[1]) * pixels.shape[1] // size[1])[None, :]
    return pixels[ys, xs]


def assert_imported(out, size=(H, W)):
    for name in MASKS:
        labels = read_frame_labels(out, name, REGISTRY, size)
        want = expected(name)
        assert labels.num_instances == len(want)
        got = {}
        for i in range(1, labels.num_instances + 1):
            cls = REGISTRY.names[labels.instance_class[i] - 1]
            got[cls] = (labels.instance == i, float(labels.instance_score[i]))
        assert set(got) == set(want)
        for cls, (pixels, score) in want.items():
            np.testing.assert_array_equal(got[cls][0], at_size(pixels, size),
                                          err_msg=f"{name} {cls}")
            assert got[cls][1] == pytest.approx(score, abs=5e-3)
    wall = REGISTRY.id_of("wall")
    sem = read_frame_labels(out, "frame-000000", REGISTRY).semantic
    np.testing.assert_array_equal(sem == wall, at_size(masks_of("frame-000000")["wall"], size))


WRITERS = {
    "grounded_sam id image": ("grounded_sam", lambda d: write_grounded_sam(MASKS, d / "g")),
    "grounded_sam per object": ("grounded_sam",
                                lambda d: write_grounded_sam(MASKS, d / "g", per_object=True)),
    "instance_pngs names": ("instance_pngs", lambda d: write_instance_pngs(MASKS, d / "p")),
    "instance_pngs csv": ("instance_pngs", lambda d: write_instance_csv(MASKS, d / "c" / "m.csv")),
    "coco polygons": ("coco", lambda d: write_coco(MASKS, d / "coco.json", rle=False)),
}


@pytest.mark.parametrize("case", list(WRITERS))
def test_each_format_round_trips_into_the_precomputed_format(tmp_path, case):
    fmt, write = WRITERS[case]
    summary = import_masks(fmt, write(tmp_path), tmp_path / "out", REGISTRY)
    assert_imported(tmp_path / "out")
    assert summary.frames == 2 and dict(summary.unknown) == {"lampshade": 1}
    assert summary.instances == {"chair": 2, "table": 1, "sofa": 1, "wall": 1}
    record = json.loads((tmp_path / "out" / "import_summary.json").read_text())
    assert record["unknown_labels"] == {"lampshade": 1}


def test_coco_rle_round_trips_and_resizes_to_the_scene(tmp_path):
    pytest.importorskip("pycocotools")
    src = write_coco(MASKS, tmp_path / "coco.json", rle=True)
    import_masks("coco", src, tmp_path / "out", REGISTRY)
    assert_imported(tmp_path / "out")
    import_masks("coco", src, tmp_path / "big", REGISTRY, size_hw=(2 * H, 2 * W))
    assert_imported(tmp_path / "big", size=(2 * H, 2 * W))


def test_strict_refuses_unknown_labels_and_writes_nothing(tmp_path):
    src = write_instance_pngs(MASKS, tmp_path / "p")
    with pytest.raises(ValueError, match=r"'lampshade' x1"):
        import_masks("instance_pngs", src, tmp_path / "out", REGISTRY, strict=True)
    assert not (tmp_path / "out").exists()


def test_cli_lists_unknown_labels_with_counts(tmp_path, capsys):
    src = write_grounded_sam(MASKS, tmp_path / "g", per_object=True)
    assert import_main(["--format", "grounded_sam", "--in", str(src), "--out",
                        str(tmp_path / "out"), "--classes", "configs/synthetic_room.py"]) == 0
    text = capsys.readouterr().out
    assert "'lampshade' 1" in text and "2 frames, 5 masks written" in text
    assert_imported(tmp_path / "out")
    # a bare class list: 'sofa' alone has no prompt word 'couch', so couch is unknown too
    import_main(["--format", "grounded_sam", "--in", str(src), "--out", str(tmp_path / "o2"),
                 "--classes", "chair,table,sofa,wall|wall|stuff"])
    assert "'couch' 1" in capsys.readouterr().out


def test_class_lists_and_names_parse():
    reg = parse_classes("chair, wall|wall|stuff")
    assert reg.names == ["chair", "wall"] and list(reg.thing_mask()) == [False, True, False]
    assert parse_classes("configs/synthetic_room.py").names == REGISTRY.names
    assert parse_scored_label("office chair(0.45)") == ("office chair", 0.45)
    assert parse_scored_label("chair") == ("chair", None)
    assert parse_instance_png_name("frame_00001_3_dining_table_0.25.png") == (
        "frame_00001", 3, "dining table", 0.25)
    assert parse_instance_png_name("frame-000000.png") is None
    assert frame_name_of("seq-01/frame-000000.color.png") == "seq-01_frame-000000"
    assert frame_name_of("rgb/1305031102.175304.png") == "1305031102.175304"
    assert frame_name_of("images/frame_00001.jpg") == "frame_00001"


def test_bad_inputs_name_the_file(tmp_path):
    src = write_grounded_sam(MASKS, tmp_path / "g")
    colour = np.zeros((H, W, 3), np.uint8)
    colour[..., 0] = 200  # a matplotlib-style rendering, not ids
    write_png(src / "frame-000000" / "mask.png", colour)
    with pytest.raises(ValueError, match=r"frame-000000/mask\.png: a colour image"):
        import_masks("grounded_sam", src, tmp_path / "out", REGISTRY)
    write_png(tmp_path / "p" / "frame-000000_mask.png", np.zeros((H, W), np.uint8))
    with pytest.raises(ValueError, match=r"not named <frame>_<k>_<class>_<score>\.png.*"
                                         r"frame-000000_mask\.png"):
        import_masks("instance_pngs", tmp_path / "p", tmp_path / "out", REGISTRY)
    (tmp_path / "r.json").write_text(json.dumps([{"image_id": 1, "category_id": 1}]))
    with pytest.raises(ValueError, match=r"r\.json: expected a COCO JSON"):
        import_masks("coco", tmp_path / "r.json", tmp_path / "out", REGISTRY)
    (tmp_path / "s.csv").write_text("file,frame,class,score\nm.png,f,chair,1.5\n")
    write_png(tmp_path / "m.png", np.ones((H, W), np.uint8))
    with pytest.raises(ValueError, match=r"s\.csv:2: score must be in \[0, 1\]"):
        import_masks("instance_pngs", tmp_path / "s.csv", tmp_path / "out", REGISTRY)
